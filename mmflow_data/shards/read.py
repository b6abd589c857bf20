"""The shard reader: an open shard's frames by K, its file attributes, and whether a
shard must be written again."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from .check import frames_table_problem, row_problem, value_problem
from .schema import (
    ALL_FIELDS,
    FRAMES_GROUP,
    NAME_LIST_ATTRS,
    PART_FIELDS,
    READABLE_SCHEMA_VERSIONS,
    SCHEMA_VERSION,
    ShardAttrs,
    ShardError,
    point_features,
    version_fault,
)


class ShardFile:
    """An open shard: frame lookup by K and the arrays of one frame. ``path`` names the
    file in errors; ``frame(k)`` -> dict of the fields that frame has, plus ``k``,
    ``empty``, ``has_flow`` and ``name`` where stored."""

    def __init__(self, path: Path, in_memory: bool = False):
        """``in_memory``: read every per-point and per-part dataset whole once, so that frames
        are numpy slices (no HDF5 read or decompression per frame)."""

        self.path = Path(path)
        self.memory: dict[str, np.ndarray] | None = None
        try:
            self.h5 = h5py.File(self.path, "r")
        except OSError as exc:
            raise ShardError(f"{self.path}: cannot open shard ({exc})") from None
        fault = version_fault(self.h5.attrs.get("schema_version"), "shard", READABLE_SCHEMA_VERSIONS)
        if fault:
            self.h5.close()
            raise ShardError(f"{self.path}: {fault}")
        try:
            g = self.h5[FRAMES_GROUP]
            self.ks = g["k"][()]
            self.offset = g["offset"][()]
            self.empty = g["empty"][()]
            self.has_flow = g["has_flow"][()]
            names = g["name"][()] if "name" in g else None
            self.names = None if names is None else [n.decode() if isinstance(n, bytes) else str(n) for n in names]
            flags = g["present"]  # looked up once: each h5py lookup costs about 0.25 ms here
            self.present = {name: flags[name][()] for name in flags}
        except (KeyError, OSError) as exc:
            self.h5.close()
            raise ShardError(
                f"{self.path}: damaged shard: its '{FRAMES_GROUP}' table is missing or unreadable "
                f"({exc}); re-run 'mmflow prepare'"
            ) from None
        problem = frames_table_problem(self) or row_problem(self.h5, self.offset, self.present)
        if problem:
            self.h5.close()
            raise ShardError(f"{self.path}: damaged shard: {problem}; re-run 'mmflow prepare'")
        self.row = {int(k): i for i, k in enumerate(self.ks)}
        # how many classes each label field indexes (its names attribute), where the shard says
        names = {attr: self.h5.attrs.get(attr) for attr in ("part_names", "coarse_names")}
        self.label_counts = {
            field: len(names[attr])
            for field, attr in (("part", "part_names"), ("part_coarse", "coarse_names"))
            if names[attr] is not None and np.ndim(names[attr]) == 1 and len(names[attr]) > 0
        }
        if in_memory:
            self.memory = self._read_all()
        # whole datasets in memory are checked once: a file whose every value passes needs no
        # check per frame (34 us a frame read with it, 19 without, on 2 cores)
        self.values_checked = self.memory is not None and value_problem(self.memory, self.label_counts) is None

    def _read_all(self) -> dict:
        try:
            return {name: self.h5[name][()] for name in ALL_FIELDS if name in self.present and name in self.h5}
        except OSError as exc:
            raise ShardError(f"{self.path}: a dataset is unreadable ({exc})") from None

    def __contains__(self, k: int) -> bool:
        return int(k) in self.row

    def count(self, k: int) -> int:
        i = self.row[int(k)]
        return int(self.offset[i + 1] - self.offset[i])

    def frame(self, k: int, fields=None) -> dict:
        """The arrays of frame K (all of ALL_FIELDS it has, or those of ``fields``)."""
        try:
            i = self.row[int(k)]
        except KeyError:
            raise ShardError(f"{self.path}: no frame {k}") from None
        s, e = int(self.offset[i]), int(self.offset[i + 1])
        out = {"k": int(k), "empty": bool(self.empty[i]), "has_flow": bool(self.has_flow[i])}
        if self.names is not None:
            out["name"] = self.names[i]
        source = self.memory if self.memory is not None else self.h5
        for name in fields if fields is not None else ALL_FIELDS:
            have = self.present.get(name)
            if have is None or not have[i]:
                continue
            try:
                out[name] = source[name][s:e] if name not in PART_FIELDS else source[name][i]
            except OSError as exc:
                raise ShardError(f"{self.path}: dataset '{name}' is unreadable ({exc})") from None
        problem = None if self.values_checked else value_problem(out, self.label_counts)
        if problem:
            raise ShardError(f"{self.path}: frame {k}: {problem}; re-run 'mmflow prepare'")
        return out

    def window(self, k: int, offsets) -> dict[int, dict]:
        """Frames K + o of this sequence for each o of ``offsets`` (never 0: frame K is the
        pair's own) that the shard reaches from K without a gap in K and that are not
        empty: o -> {"points" (N_o, 3) m, "feat" (N_o, 2) [velocity m/s, power], "part"
        (N_o,) where stored}. A frame beyond a missing K is left out, never paired across
        the gap; so is an empty one."""
        out = {}
        for o in offsets:
            step = 1 if o > 0 else -1
            if not all((k + j) in self for j in range(step, o + step, step)):
                continue
            fr = self.frame(k + o, WINDOW_FIELDS)
            if fr["empty"] or "points" not in fr or not len(fr["points"]):
                continue
            out[int(o)] = window_frame(fr, point_features(fr))
        return out

    def close(self) -> None:
        self.h5.close()


#: The per-point fields of a window's frames (``ShardFile.window``).
WINDOW_FIELDS = ("points", "velocity", "power", "part")


def window_frame(frame: dict, feat: np.ndarray) -> dict:
    """A window's entry for a frame read by ``ShardFile.frame``: its points, features
    ``feat`` (N, 2) and part labels where stored."""
    return {"points": frame["points"], "feat": feat, **({"part": frame["part"]} if "part" in frame else {})}


def read_attrs(path: Path) -> ShardAttrs:
    """File attributes of a shard, JSON-decoded where they were encoded."""

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise ShardError(f"{path}: cannot open shard ({exc})") from None
    with f:
        out = {}
        for k, v in f.attrs.items():
            if k in NAME_LIST_ATTRS and isinstance(v, np.ndarray):
                v = [x.decode() if isinstance(x, bytes) else str(x) for x in v]
            elif isinstance(v, str) and v[:1] in "[{":
                try:
                    v = json.loads(v)
                except json.JSONDecodeError:
                    pass
            out[k] = v.item() if isinstance(v, np.generic) else v
        return ShardAttrs.from_file(out, path)


def redo_reason(path: Path, config: dict | None = None, expect: tuple[str, str] | None = None) -> str | None:
    """Why the shard at ``path`` must be (re)written, or None when it is complete: missing,
    unreadable, unfinished, another schema version, rows that disagree with its frames
    table, made with another ``config`` (compared as JSON) than the one asked for, or
    holding another (split, sequence) than ``expect``, the ones this run writes there."""
    if not Path(path).exists():
        return "missing"
    try:
        a = read_attrs(path)
    except Exception:
        return "unreadable"
    if not a.complete:
        return "not finished"
    if a.schema_version != SCHEMA_VERSION:
        return f"schema version {a.schema_version}"
    if config is not None and json.loads(json.dumps(a.config)) != json.loads(json.dumps(config)):
        return "made with another configuration"
    if expect is not None and (a.split, a.sequence) != tuple(expect):
        return f"holds {a.split}/{a.sequence}, where this run writes {expect[0]}/{expect[1]}"
    try:
        ShardFile(path).close()
    except ShardError as exc:
        return str(exc).split(": ", 1)[-1]
    return None
