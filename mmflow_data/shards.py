"""The one definition of the HDF5 shard schema: names, dtypes, attributes, version;
the atomic writer, the index, and the sample reader used by the model package.

Layout: ``OUT/<split>/<sequence-id>.h5`` (e.g. ``OUT/train/train/sequence_3.h5``), one file
per sequence. The per-point rows of all its frames are concatenated, one dataset per field
(``/points`` (R, 3), ``/flow`` (R, 3), ...), and the per-part fields stacked per frame
(``/part_transforms`` (F, P, 4, 4), ...). The group ``/frames`` holds, per stored frame in
ascending K: ``k`` (F,), ``offset`` (F + 1,) (frame f owns rows offset[f]:offset[f+1]),
``empty`` and ``has_flow`` (F,), optionally ``name`` (F,), and ``present/<field>`` (F,):
whether frame f has that field (rows of frames without it are zero-filled). The pair
(K, K+1) reads frame K and frame K+1. ``OUT/index.json`` lists every pair sample so any
sample opens in O(1). Few, large datasets keep writing and reading fast.
"""

from __future__ import annotations

import copy
import io
import json
import os
from collections import Counter
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import NamedTuple

import h5py
import numpy as np

from .errors import UserError
from .files import atomic_write, safe_relative, without_tail

SCHEMA_VERSION = 4
#: Versions the reader reads: 3 is 4 without label_margin_m and gt_error_bound_m (absent
#: from its samples, as any field a frame does not have).
READABLE_SCHEMA_VERSIONS = (3, 4)
INDEX_FILE = "index.json"
#: Present in a shard folder while a run that writes it (prepare, import) has not finished:
#: its index, if any, does not describe the folder, and readers refuse it.
UNFINISHED_MARKER = ".unfinished"
#: The radar frame, written on every dataset that holds positions or vectors.
RADAR_FRAME = "radar frame: X right, Y depth (boresight), Z up; radar at the origin"
#: How the rows of a shard are laid out, written on the root as its ``layout`` attribute.
LAYOUT = (
    "One file per sequence. Per-point datasets concatenate the rows of all stored frames; frame f (in "
    "ascending K, frames/k[f]) owns rows frames/offset[f]:frames/offset[f+1]. Per-part datasets "
    "(part_transforms, part_valid, part_residual_mm) have one row per frame. frames/present/<field>[f] "
    "says whether frame f has <field>; its rows are zero-filled where it does not. Pair fields of frame K "
    "(flow, flow_valid, prior_radial, ...) describe the pair K -> K+1, present where frames/has_flow[f]."
)
#: The frame rate (Hz) of an imported milliFlow clip, whose release files do not store one:
#: the rate OpenSceneFlow's timestamps for such clips have always been made at. Written on
#: every imported clip; a clip imported before it was written reads it back from here.
MILLIFLOW_FPS_HZ = 10.0
#: Attributes whose value is a list of names: written as HDF5 string arrays.
NAME_LIST_ATTRS = ("part_names", "coarse_names", "label_names")


@dataclass(frozen=True)
class Field:
    """One dataset of the schema: dtype, trailing shape after the row axis, units, what
    it holds, and whether it is expressed in the radar frame."""

    dtype: str
    shape: tuple[int, ...]
    units: str
    description: str
    in_radar_frame: bool = False

    def attrs(self) -> dict:
        """The HDF5 attributes written on the dataset."""
        out = {"units": self.units, "description": self.description}
        if self.in_radar_frame:
            out["frame"] = RADAR_FRAME
        return out


#: Per-point datasets of every frame (N rows: the points of frame K's own crop).
FRAME_FIELDS: dict[str, Field] = {
    "points": Field("float32", (3,), "m", "cropped return positions x, y, z", True),
    "velocity": Field("float32", (), "m/s", "radial velocity as recorded (raw column 4)"),
    "power": Field("float32", (), "dB", "power as recorded (raw column 5); intensity for milliFlow"),
    "raw_index": Field("uint32", (), "1", "row of the point in the raw radar frame file"),
    "part": Field("uint8", (), "1", "body part of the nearest bone, an index into the root attribute part_names"),
    "part_coarse": Field("uint8", (), "1", "coarse class, an index into the root attribute coarse_names"),
    "prior_doppler": Field(
        "float32", (3,), "m per frame", "measured Doppler prior alpha*sigma*v/C along the line of sight", True
    ),
    "label_margin_m": Field(
        "float32",
        (),
        "m",
        "distance to the nearest bone of another part minus the distance to "
        "the nearest bone of the label's part: small where the label may be the other part's "
        "(mmflow_data.confidence.label_margin)",
    ),
}
#: Datasets present only where frame K+1 exists (the pair K -> K+1).
PAIR_FIELDS: dict[str, Field] = {
    "flow": Field("float32", (3,), "m per frame", "ground-truth flow K -> K+1, s = T_part p - p", True),
    "flow_valid": Field("bool", (), "1", "False where the point's part transform is invalid (flow is zero there)"),
    "prior_radial": Field(
        "float32",
        (3,),
        "m per frame",
        "radial projection of the ground-truth flow (derived "
        "from the ground truth: a training prior, an oracle at test time)",
        True,
    ),
}
#: Optional per-point pair datasets.
OPTIONAL_PAIR_FIELDS: dict[str, Field] = {
    "flow_mesh": Field("float32", (3,), "m per frame", "non-rigid flow from the nearest mesh vertices", True),
    "flow_true": Field(
        "float32",
        (3,),
        "m per frame",
        "synthetic data only: the true displacement of the surface point each return came from",
        True,
    ),
    "gt_error_bound_m": Field(
        "float32",
        (),
        "m per frame",
        "bound on the rigid rule's annotation error of the flow "
        "at this return: offset + skin + label terms (mmflow_data.confidence); 0 where "
        "flow_valid is False; written for the rigid flow rule only",
    ),
}
#: Per-part datasets of a pair.
PART_FIELDS: dict[str, Field] = {
    "part_transforms": Field(
        "float64",
        (4, 4),
        "m (translation)",
        "per-part SE(3) K -> K+1 as 4x4 matrices, rows in part_names order; NaN where invalid",
        True,
    ),
    "part_valid": Field("bool", (), "1", "the part's transform is valid"),
    "part_residual_mm": Field(
        "float32",
        (),
        "mm",
        "RMS of the part transform applied to the part's own mesh vertices against their positions at K+1",
    ),
}

ALL_FIELDS: dict[str, Field] = {**FRAME_FIELDS, **PAIR_FIELDS, **OPTIONAL_PAIR_FIELDS, **PART_FIELDS}
#: The datasets of the frames/ group.
FRAME_TABLE: dict[str, Field] = {
    "k": Field("int64", (), "frame", "K of each stored frame, ascending"),
    "offset": Field("int64", (), "row", "frame f owns per-point rows offset[f]:offset[f+1] (F + 1 entries)"),
    "empty": Field("bool", (), "1", "the frame's crop holds no point"),
    "has_flow": Field("bool", (), "1", "the pair K -> K+1 was annotated (pair fields present)"),
    "name": Field("str", (), "", "the source sample's name (milliFlow)"),
}


def _features(frame: dict) -> np.ndarray:
    """(N, 2) [velocity m/s (0 where the source has none), power or intensity] of a frame."""
    power = frame["power"]
    vel = frame["velocity"] if "velocity" in frame else np.zeros_like(power)
    return np.stack([vel, power], axis=-1).astype(np.float32)


class ShardError(UserError):
    """A shard or shard folder is missing, incomplete or of an unknown schema version."""


@dataclass(frozen=True)
class ShardAttrs:
    """A shard's file attributes: their one definition. ``write_sequence_shard`` writes
    them and ``read_attrs`` reads them back; a key an older shard lacks takes the
    default named here, and a key this version does not know is passed over.

    sequence, split: the sequence's id ('train/sequence_0') and split.
    source_path: the raw sequence folder (mmBody) or clip folder (milliFlow) read.
    source_format: 'mmbody' (annotated from raw frames here) or 'milliflow' (imported).
    fps: frames per second (Hz) of the sequence: prepare's C, or the source's own rate
        (MILLIFLOW_FPS_HZ for an imported milliFlow clip that does not store one).
    created, package_version: when and by which version of this package.
    has_doppler: whether the points carry a measured Doppler velocity.
    power_is: what the ``power`` field holds ('power' in dB, or milliFlow's 'intensity').
    part_names, coarse_names, label_names: the names of ``part``, ``part_coarse`` and,
        for imported sources, the source's own classes; skeleton_parents (55,): each
        SMPL-X joint's parent (-1 at the root), mmBody only.
    prior_radial_source, prior_doppler_source: where the two radial priors come from.
    config: the PrepareConfig the shard was made with (mmBody; ``None`` when imported),
        and its main settings repeated as fields for readers that do not parse it:
        radius_m (m), crop_to, fps (Hz), doppler_scale, doppler_sign, solver, flow_rule.
    skipped_frames, skipped_pairs, truth_unreadable: frame K (as text) -> why it was
        left out; nonfinite_rows_dropped: frame K -> radar rows dropped as NaN or inf.
    pair_layout: how samples map to frames when that is not (K, K + 1) (milliFlow).
    layout, schema_version, complete: written by the writer itself (``LAYOUT``,
        ``SCHEMA_VERSION``, and True once every dataset is in place)."""

    sequence: str
    split: str
    source_path: str = ""
    source_format: str = "mmbody"  # the only source before milliFlow's import existed
    created: str = ""
    package_version: str = ""
    has_doppler: bool = True
    power_is: str = "power"
    part_names: tuple[str, ...] = ()
    coarse_names: tuple[str, ...] = ()
    label_names: tuple[str, ...] = ()
    skeleton_parents: tuple[int, ...] = ()
    prior_radial_source: str = ""
    prior_doppler_source: str = ""
    config: dict | None = None
    radius_m: float | None = None
    crop_to: str | None = None
    fps: float | None = None
    doppler_scale: float | None = None
    doppler_sign: float | None = None
    solver: str | None = None
    flow_rule: str | None = None
    skipped_frames: dict = field(default_factory=dict)
    skipped_pairs: dict = field(default_factory=dict)
    truth_unreadable: dict = field(default_factory=dict)
    nonfinite_rows_dropped: dict = field(default_factory=dict)
    pair_layout: str = ""
    layout: str = LAYOUT
    schema_version: int = SCHEMA_VERSION
    complete: bool = False

    @classmethod
    def from_file(cls, values: dict, path) -> "ShardAttrs":
        """The attributes as read from ``path`` (decoded): ShardError naming the file when
        a required one is missing."""
        known = {f.name for f in fields(cls)}
        kept = {k: v for k, v in values.items() if k in known}
        missing = [
            f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING and f.name not in kept
        ]
        if missing:
            raise ShardError(f"{path}: not a shard of this project (no file attribute {', '.join(missing)})")
        for k in NAME_LIST_ATTRS + ("skeleton_parents",):
            if k in kept:
                kept[k] = tuple(kept[k])
        if kept.get("source_format") == "milliflow":
            kept.setdefault("fps", MILLIFLOW_FPS_HZ)
        return cls(**kept)


FRAMES_GROUP = "frames"


class SequenceRows(NamedTuple):
    """The frames of one sequence as ``write_sequence_shard`` lays them out: frame
    numbers ``ks`` (F,), their records ``recs``, points per frame ``counts`` (F,) and the
    first row of each frame ``offset`` (F + 1,), in the concatenated per-point datasets."""

    ks: list[int]
    recs: list[dict]
    counts: np.ndarray
    offset: np.ndarray


def write_sequence_shard(path: Path, frames: dict[int, dict[str, np.ndarray]], attrs: ShardAttrs) -> None:
    """Write one sequence atomically (``atomic_write``). ``frames`` maps K to its arrays
    (FRAME_FIELDS, plus PAIR/PART fields when K+1 exists), ``"empty"`` and optionally
    ``"name"``; every record has ``points``."""
    ks = sorted(frames)
    recs = [frames[k] for k in ks]
    counts = np.array([len(r["points"]) for r in recs], np.int64)
    rows = SequenceRows(ks, recs, counts, np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))

    def fill(f) -> None:
        _write_frames_table(f, ks, recs, rows.offset)
        for name, fld in ALL_FIELDS.items():
            have = np.array([name in r for r in recs], bool)
            if have.any():
                flag = f[FRAMES_GROUP]["present"].create_dataset(name, data=have)
                flag.attrs.update(units="1", description=f"frame f has '{name}' (rows zero-filled where not)")
                _write_field(f, path, name, fld, rows, have)
        _write_root_attrs(f, attrs)

    atomic_write(path, hdf5_bytes(fill))


def hdf5_bytes(fill) -> bytes:
    """An HDF5 file built in memory by ``fill(h5py.File)``, as bytes. The disk sees only a
    plain write of the finished bytes: a full disk is then an ordinary OSError, never an
    HDF5 write failing half-way (which can crash the HDF5 library)."""

    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        fill(f)
    return buf.getvalue()


def _write_root_attrs(f, attrs: ShardAttrs) -> None:
    """File attributes: name lists as string arrays, other lists and dicts as JSON (unset
    ones left out), the layout, the schema version, and ``complete`` last."""
    values = asdict(attrs)
    for key in ("layout", "schema_version", "complete"):
        values.pop(key)
    for key, val in values.items():
        if val is None or (isinstance(val, tuple) and not val):  # unset: the reader gives back the default
            continue
        if key in NAME_LIST_ATTRS:
            f.attrs.create(key, [str(v) for v in val], dtype=h5py.string_dtype())
        elif isinstance(val, (dict, list, tuple)) and key != "skeleton_parents":
            f.attrs[key] = json.dumps(val)
        else:
            f.attrs[key] = val
    f.attrs["layout"] = LAYOUT
    f.attrs["schema_version"] = SCHEMA_VERSION
    f.attrs["complete"] = True


def _write_frames_table(f, ks: list[int], recs: list[dict], offset: np.ndarray) -> None:
    """The ``frames/`` group: k, offset, empty, has_flow, optional name, present/."""

    g = f.create_group(FRAMES_GROUP)
    g["k"] = np.array(ks, np.int64)
    g["offset"] = offset
    g["empty"] = np.array([bool(r.get("empty", False)) for r in recs], bool)
    g["has_flow"] = np.array(["flow" in r for r in recs], bool)
    if any("name" in r for r in recs):
        g.create_dataset("name", data=[str(r.get("name", "")) for r in recs], dtype=h5py.string_dtype())
    for name in g:
        g[name].attrs.update(FRAME_TABLE[name].attrs())
    present = g.create_group("present")
    present.attrs["description"] = "present/<field>[f]: frame f has <field> (its rows are zero-filled otherwise)"


def _write_field(f, path: Path, name: str, fld: Field, rows: SequenceRows, have: np.ndarray) -> None:
    """One dataset: per-point rows concatenated over frames, or per-part rows stacked per
    frame; rows of frames without the field (``have`` (F,) false) are zero-filled."""
    ks, recs, counts, offset = rows
    per_point = name not in PART_FIELDS
    first = np.asarray(recs[int(np.argmax(have))][name])
    trail = fld.shape if per_point else first.shape
    data = np.zeros((int(offset[-1]) if per_point else len(recs), *trail), dtype=fld.dtype)
    for i in np.flatnonzero(have):
        a = np.asarray(recs[i][name], dtype=fld.dtype)
        if per_point and len(a) != counts[i]:
            raise ValueError(f"{path}: frame {ks[i]}: '{name}' has {len(a)} rows, 'points' has {counts[i]}")
        data[slice(offset[i], offset[i + 1]) if per_point else i] = a
    comp = (
        dict(compression="gzip", compression_opts=1, chunks=(min(len(data), 16384), *trail)) if data.size > 64 else {}
    )
    f.create_dataset(name, data=data, **comp).attrs.update(fld.attrs())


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
            out[int(o)] = window_frame(fr, _features(fr))
        return out

    def close(self) -> None:
        self.h5.close()


#: The per-point fields of a window's frames (``ShardFile.window``).
WINDOW_FIELDS = ("points", "velocity", "power", "part")


def window_frame(frame: dict, feat: np.ndarray) -> dict:
    """A window's entry for a frame read by ``ShardFile.frame``: its points, features
    ``feat`` (N, 2) and part labels where stored."""
    return {"points": frame["points"], "feat": feat, **({"part": frame["part"]} if "part" in frame else {})}


def shard_root(shard: Path) -> Path | None:
    """The shard folder (the nearest folder with INDEX_FILE) that holds ``shard``, or None."""
    shard = Path(shard)
    return next((p for p in [shard.parent, *shard.parents] if (p / INDEX_FILE).is_file()), None)


def shard_inputs(root: Path, files=None) -> list[Path]:
    """Everything a command that reads the shards of ``root`` reads, for the output rule:
    the folder, its index, every shard file (or those of ``files``, relative) and each
    one's raw source folder."""
    root = Path(root)
    rels = sorted({s["file"] for s in load_index(root)["samples"]}) if files is None else list(files)
    out = [root, root / INDEX_FILE]
    for rel in rels:
        out += [root / rel, *raw_sources(read_attrs(root / rel))]
    return out


def raw_sources(attrs: "ShardAttrs") -> list[Path]:
    """The raw data a shard was made from, for the output rule: its source folder and the
    dataset around it (the source less the sequence's folders, and for milliFlow the split's
    folder too), where the source path ends in the sequence. A hand-edited source of ``/``
    or a relative one is left out: it names no dataset."""
    if not attrs.source_path:
        return []
    source = Path(attrs.source_path)
    dataset = without_tail(source, attrs.sequence)
    if dataset is not None and attrs.source_format == "milliflow":
        dataset = dataset.parent
    return [p for p in (source, dataset) if p is not None and p.is_absolute() and p != Path(p.anchor)]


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


#: The per-point fields that are distances: finite and never negative.
NON_NEGATIVE_FIELDS = ("gt_error_bound_m", "label_margin_m")


#: The per-point fields that hold a measured or derived quantity: finite wherever stored
#: (prepare drops non-finite radar rows and pairs; a hand-edited inf would reach a model).
FINITE_FIELDS = ("points", "velocity", "power", "prior_doppler", "flow", "prior_radial", "flow_mesh", "flow_true")


def value_problem(frame: dict, label_counts: dict[str, int]) -> str | None:
    """What is wrong with the values of one frame as read, or None: the quantities
    (``FINITE_FIELDS``) finite, the distance fields (``NON_NEGATIVE_FIELDS``) finite and at
    least 0, and every label below its class count."""
    for name in FINITE_FIELDS:
        values = frame.get(name)
        if values is not None and not np.isfinite(values).all():
            return f"{name} holds NaN or inf"
    for name in NON_NEGATIVE_FIELDS:
        values = frame.get(name)
        if values is not None and len(values) and not (np.isfinite(values).all() and (values >= 0).all()):
            return f"{name} holds NaN, inf or a negative distance"
    for name, count in label_counts.items():
        labels = frame.get(name)
        if labels is not None and len(labels) and int(labels.max()) >= count:
            return f"{name} holds label {int(labels.max())}, beyond its {count} classes"
    return None


def frames_table_problem(sf: "ShardFile") -> str | None:
    """What is wrong with an open shard's frames table, or None: the file is marked
    complete, K is strictly increasing, every per-frame flag is one per frame, and a frame
    marked ``has_flow`` has its flow present."""
    if not bool(sf.h5.attrs.get("complete", False)):
        return "it is marked incomplete (an interrupted write)"
    fps = sf.h5.attrs.get("fps")
    if fps is not None and not (np.ndim(fps) == 0 and np.isreal(fps) and np.isfinite(fps) and fps > 0):
        return f"its frame rate attribute fps = {fps} is not a positive number of frames per second"
    n = len(sf.ks)
    if sf.ks.ndim != 1 or np.any(np.diff(sf.ks) <= 0):
        return "frames/k is not strictly increasing"
    lengths = {"offset": len(sf.offset) - 1, "empty": len(sf.empty), "has_flow": len(sf.has_flow)}
    lengths.update({f"present/{name}": len(flags) for name, flags in sf.present.items()})
    wrong = next((name for name, length in lengths.items() if length != n), None)
    if wrong is not None:
        return f"frames/{wrong} has {lengths[wrong]} entries for {n} frames"
    flow = sf.present.get("flow")
    if np.any(sf.has_flow) and (flow is None or np.any(np.asarray(sf.has_flow, bool) & ~np.asarray(flow, bool))):
        return "a frame marked has_flow has no flow"
    return None


def row_problem(h5, offset: np.ndarray, present: dict) -> str | None:
    """What is wrong with a shard's datasets against its frames table, or None: every
    field marked present must exist with offset[-1] rows (per point) or one row per
    frame (per part), and ``points`` must exist."""
    offset = np.asarray(offset)
    if (
        offset.ndim != 1
        or offset.dtype.kind not in "iu"
        or len(offset) < 1
        or offset[0] != 0
        or np.any(np.diff(offset) < 0)
    ):
        return "frames/offset is not a non-decreasing row offset starting at 0"
    n_rows, n_frames = int(offset[-1]), len(offset) - 1
    datasets = schema_datasets(h5)
    if "points" not in datasets:
        return "dataset 'points' is missing"
    for name in present:
        if name not in datasets:
            return f"dataset '{name}' is missing"
        want = n_frames if name in PART_FIELDS else n_rows
        if datasets[name].shape[0] != want:
            return f"dataset '{name}' has {datasets[name].shape[0]} rows, the frames table says {want}"
    return schema_problem(datasets)


def schema_datasets(h5) -> dict:
    """The datasets of a shard's root that are ALL_FIELDS, by name, each looked up once (a
    member of such a name that is not a dataset counts as missing)."""
    found = {name: h5.get(name) for name in h5 if name in ALL_FIELDS}
    return {name: d for name, d in found.items() if isinstance(d, h5py.Dataset)}


def schema_problem(datasets: dict) -> str | None:
    """The first of ``datasets`` (``schema_datasets``) whose dtype or trailing shape is not
    the schema's (``points`` as int64 would train on truncated coordinates, ``flow`` of
    shape (R, 2) would be read as garbage), or None."""
    for name, fld in ALL_FIELDS.items():
        if name not in datasets:
            continue
        d = datasets[name]
        if d.dtype != np.dtype(fld.dtype):
            return f"dataset '{name}' has dtype {d.dtype}, the schema's is {fld.dtype}"
        trailing = tuple(d.shape[2:]) if name in PART_FIELDS else tuple(d.shape[1:])  # per part: (frames, P, ...)
        if trailing != fld.shape:
            return f"dataset '{name}' has shape {d.shape}, the schema's is (rows, {', '.join(map(str, fld.shape))})"
    return None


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


def shard_samples(path: Path, rel: str) -> list[dict]:
    """Index entries of one shard: every frame with flow whose K+1 frame exists."""
    sf = ShardFile(path)
    try:
        split, seq = sf.h5.attrs["split"], sf.h5.attrs["sequence"]
        return [
            {
                "split": str(split),
                "sequence": str(seq),
                "file": rel,
                "k": int(k),
                "points": sf.count(k),
                "points_next": sf.count(k + 1),
            }
            for k, flow in zip(sf.ks, sf.has_flow)
            if flow and (k + 1) in sf
        ]
    finally:
        sf.close()


def mark_unfinished(out_dir: Path, command: str) -> None:
    """Mark a shard folder as being written by ``command`` until ``write_index`` ends the
    run: a run that dies (a full disk, a kill) leaves the mark, and readers refuse the folder."""
    atomic_write(Path(out_dir) / UNFINISHED_MARKER, f"{command} started and has not finished\n")


def write_index(out_dir: Path, shard_files: list[Path]) -> dict:
    """Rebuild ``index.json`` from the given complete shards (atomically), the last write
    of a run: it removes the folder's unfinished mark."""
    out_dir = Path(out_dir)
    samples = []
    for p in sorted(shard_files):
        samples += shard_samples(p, str(p.relative_to(out_dir)))
    index = {
        "schema_version": SCHEMA_VERSION,
        "samples": samples,
        "splits": {s: sum(1 for x in samples if x["split"] == s) for s in sorted({x["split"] for x in samples})},
    }
    atomic_write(out_dir / INDEX_FILE, json.dumps(index, indent=0))
    (out_dir / UNFINISHED_MARKER).unlink(missing_ok=True)
    return index


#: Keys and types every index sample must have.
_SAMPLE_KEYS = {"split": str, "sequence": str, "file": str, "k": int, "points": int, "points_next": int}


def load_index(out_dir: Path) -> dict:
    """The index of a shard folder, checked: ShardError naming the file when it is
    missing, not JSON, of another version, or not shaped as this package writes it."""

    p = Path(out_dir) / INDEX_FILE
    mark = Path(out_dir) / UNFINISHED_MARKER
    if mark.is_file():
        started = mark.read_text(errors="replace").split(" started")[0].strip()[:40] or "the run writing it"
        raise ShardError(f"{out_dir}: {started} did not finish writing this folder; run it again to resume")
    if not p.is_file():
        raise ShardError(f"{out_dir}: no {INDEX_FILE}; is this a shard folder written by 'mmflow prepare'?")
    try:
        index = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise ShardError(f"{p}: not valid JSON ({str(exc)[:80]}); re-run 'mmflow prepare'") from None
    if not isinstance(index, dict) or not isinstance(index.get("samples"), list):
        raise ShardError(f"{p}: not a shard index (expected an object with a 'samples' list)")
    for i, smp in enumerate(index["samples"]):
        bad = not isinstance(smp, dict) or any(
            not isinstance(smp.get(k), t) or isinstance(smp.get(k), bool) for k, t in _SAMPLE_KEYS.items()
        )
        if bad:
            raise ShardError(f"{p}: sample {i} is malformed (expected {', '.join(_SAMPLE_KEYS)})")
        try:
            safe_relative(smp["file"], "shard file")
        except ValueError as exc:
            raise ShardError(f"{p}: sample {i}: {exc}") from None
    seen = set()
    for smp in index["samples"]:
        key = (smp["file"], smp["k"])
        if key in seen:
            raise ShardError(
                f"{p}: lists pair {smp['k']} of {smp['file']} twice (an edited index would count it "
                "twice); re-run 'mmflow prepare' to rebuild it"
            )
        seen.add(key)
    fault = version_fault(index.get("schema_version"), "shard", READABLE_SCHEMA_VERSIONS)
    if fault:
        raise ShardError(f"{p}: {fault}")
    return index


def version_fault(version, kind: str, readable: tuple[int, ...], redo: str = "re-run 'mmflow prepare'") -> str | None:
    """What is wrong with a file's stored schema ``version`` for this package, which reads
    the versions ``readable``, or None: not a number (a damaged file), newer than this
    package (upgrade it: ``redo`` would write an older one), or older than it reads."""
    if isinstance(version, np.generic):
        version = version.item()
    if not isinstance(version, int) or isinstance(version, bool):
        shown = version.decode(errors="replace") if isinstance(version, bytes) else version
        return f"damaged file: its schema_version {shown!r} is not a number"
    reads = ", ".join(map(str, readable))
    if version > max(readable):
        return f"{kind} schema version {version} was written by a newer mmflow (this one reads {reads}); upgrade mmflow"
    if version not in readable:
        return f"{kind} schema version {version} is not supported (this one reads {reads}); {redo}"
    return None


def index_problem(f: "ShardFile", entries: list[dict]) -> str | None:
    """What the index entries of one shard file say that the file does not hold (its
    sequence, split, a pair or a point count), or None."""
    for key in ("sequence", "split"):
        held = str(f.h5.attrs.get(key))
        if held != entries[0][key]:
            return f"holds {key} {held!r}, but {INDEX_FILE} lists it as {entries[0][key]!r}"
    for s in entries:
        k = s["k"]
        if k not in f or k + 1 not in f:
            return f"{INDEX_FILE} lists pair {k}, but the file has no frame {k if k not in f else k + 1}"
        held = (f.count(k), f.count(k + 1))
        if held != (s["points"], s["points_next"]):
            return (
                f"{INDEX_FILE} gives pair {k} {s['points']} and {s['points_next']} points, "
                f"the file holds {held[0]} and {held[1]}"
            )
    return None


class ShardDataset:
    """Pair samples of a shard folder, optionally one split. ``len()`` and ``ds[i]``.

    A sample is a dict of numpy arrays: pc1 (N, 3), pc2 (M, 3), feat1 (N, 2) and
    feat2 (M, 2) as [velocity m/s, power], flow (N, 3), flow_valid (N,), prior_radial
    and prior_doppler (N, 3), part and part_coarse (N,), part_transforms (P, 4, 4),
    part_valid (P,), raw_index / raw_index2 (rows in the raw frames K and K+1) where the
    source has them, plus 'sequence' and 'k'. Files open lazily, once per process;
    ``in_memory`` holds each file's datasets decoded in memory from its first use on
    (training reads every frame many times; see ``diff_model.data.pairs.IN_MEMORY_LIMIT_BYTES``).
    With ``window_offsets`` a sample also holds ``window``: the frames K + o of its
    sequence (``ShardFile.window``), for models that look at more than the pair.
    """

    def __init__(
        self,
        out_dir: Path | str,
        split: str | None = None,
        in_memory: bool = False,
        window_offsets: tuple[int, ...] = (),
    ):
        self.out_dir = Path(out_dir)
        self.in_memory = in_memory
        self.window_offsets = tuple(window_offsets)
        index = load_index(self.out_dir)
        self.samples = [s for s in index["samples"] if split is None or s["split"] == split]
        self.splits = dict(Counter(s["split"] for s in index["samples"]))  # every split's pairs, in index order
        self.split = split
        self._files: dict[str, object] = {}
        self._pid = os.getpid()
        self._by_file: dict[str, list[dict]] = {}
        for smp in index["samples"]:
            self._by_file.setdefault(smp["file"], []).append(smp)

    def with_window(self, window_offsets: tuple[int, ...]) -> "ShardDataset":
        """This dataset, its samples also holding the frames K + o of ``window_offsets``:
        a copy (this one is left as it is) that shares the open files, so that shards held
        in memory are not read twice."""
        out = copy.copy(self)
        out.window_offsets = tuple(window_offsets)
        return out

    def check_index(self) -> None:
        """Open every shard file of the samples, so that an index that does not describe
        its files (another sequence or split, a pair or point count the file does not hold)
        is a ShardError now, before anything trusts its counts."""
        for rel in dict.fromkeys(s["file"] for s in self.samples):
            self._file(rel)

    def __len__(self) -> int:
        return len(self.samples)

    def _file(self, rel: str) -> ShardFile:
        if os.getpid() != self._pid:  # a forked worker must not share HDF5 handles
            self._files, self._pid = {}, os.getpid()
        f = self._files.get(rel)
        if f is None:
            f = ShardFile(self.out_dir / rel, self.in_memory)
            problem = index_problem(f, self._by_file[rel])
            if problem:
                f.close()
                raise ShardError(f"{self.out_dir / rel}: {problem}; re-run 'mmflow prepare' to rebuild the index")
            self._files[rel] = f
        return f

    def attrs(self, i: int = 0) -> ShardAttrs:
        """The file attributes of sample ``i``'s shard."""
        return read_attrs(self.out_dir / self.samples[i]["file"])

    @property
    def has_doppler(self) -> bool:
        """Whether the shards carry measured Doppler (velocity and prior_doppler)."""
        return self.attrs().has_doppler if self.samples else False

    def __getitem__(self, i: int) -> dict:
        s = self.samples[i]
        f = self._file(s["file"])
        g = f.frame(s["k"])
        with_next = 1 in self.window_offsets  # frame K + 1 is also in the window: read its labels with it
        h = f.frame(s["k"] + 1, ("points", "velocity", "power", "raw_index") + (("part",) if with_next else ()))
        out = {
            "pc1": g.pop("points"),
            "pc2": h["points"],
            "feat1": _features(g),
            "feat2": _features(h),
            "sequence": s["sequence"],
            "k": s["k"],
        }
        for name in ALL_FIELDS:
            if name not in ("velocity", "power") and name in g:
                out[name] = g[name]
        if "raw_index" in h:
            out["raw_index2"] = h["raw_index"]
        if self.window_offsets:
            out["window"] = f.window(s["k"], [o for o in self.window_offsets if o != 1])
            if with_next and len(h["points"]):  # frame K + 1 as read for pc2, not read again
                out["window"][1] = window_frame(h, out["feat2"])
        return out

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files = {}
