"""The shard writer: one sequence's frames laid out as the schema says, built in memory
and written atomically."""

from __future__ import annotations

import io
import json
from dataclasses import asdict
from pathlib import Path
from typing import NamedTuple

import h5py
import numpy as np

from ..files import atomic_write
from .schema import (
    ALL_FIELDS,
    FRAME_TABLE,
    FRAMES_GROUP,
    LAYOUT,
    NAME_LIST_ATTRS,
    PART_FIELDS,
    SCHEMA_VERSION,
    Field,
    ShardAttrs,
)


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
