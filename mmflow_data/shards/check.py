"""The integrity checks of a shard as read: values, frames table, rows and schema. Each
returns what is wrong, in words, or None."""

from __future__ import annotations

import h5py
import numpy as np

from .schema import ALL_FIELDS, PART_FIELDS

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


def frames_table_problem(sf) -> str | None:
    """What is wrong with the frames table of ``sf``, an open ``ShardFile``, or None: the file is marked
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
