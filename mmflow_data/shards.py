"""The one definition of the HDF5 shard schema: names, dtypes, attributes, version;
the atomic writer, the index, and the sample reader used by the model package.

Layout: ``OUT/<split>/<sequence-id>.h5`` (e.g. ``OUT/train/train/sequence_3.h5``), one
group per frame K named ``f"{K:06d}"``; the pair (K, K+1) reads group K and group K+1.
``OUT/index.json`` lists every pair sample so any sample opens in O(1).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SCHEMA_VERSION = 1
INDEX_FILE = "index.json"


@dataclass(frozen=True)
class Field:
    dtype: str
    shape: tuple[int, ...]  # trailing shape after the point axis (or the full shape for per-frame)
    doc: str


#: Per-point datasets of every frame group (N points of frame K's own crop).
FRAME_FIELDS: dict[str, Field] = {
    "points": Field("float32", (3,), "cropped xyz, radar frame (X right, Y depth, Z up), m"),
    "velocity": Field("float32", (), "radial velocity as recorded (column 4), m/s"),
    "power": Field("float32", (), "power (column 5), dB-like"),
    "raw_index": Field("uint32", (), "row of the point in the raw radar frame"),
    "part": Field("uint8", (), "body part of the nearest bone (see attrs part_names)"),
    "part_coarse": Field("uint8", (), "coarse class: head, torso, left/right arm, left/right leg"),
    "prior_doppler": Field("float32", (3,), "measured prior alpha*sigma*v/C * r_hat, m per frame"),
}
#: Datasets present only where frame K+1 exists (the pair K -> K+1).
PAIR_FIELDS: dict[str, Field] = {
    "flow": Field("float32", (3,), "ground-truth flow s = T_part p - p, m per frame"),
    "flow_valid": Field("bool", (), "False where the point's part transform is invalid"),
    "prior_radial": Field("float32", (3,), "radial projection of the ground-truth flow (training prior)"),
}
#: Optional per-point pair datasets.
OPTIONAL_PAIR_FIELDS: dict[str, Field] = {
    "flow_mesh": Field("float32", (3,), "non-rigid flow from the nearest mesh vertices, m per frame"),
    "flow_true": Field("float32", (3,), "synthetic data only: the true surface displacement, m per frame"),
}
#: Per-part datasets of a pair.
PART_FIELDS: dict[str, Field] = {
    "part_transforms": Field("float64", (4, 4), "per-part SE(3) K -> K+1 (NaN where invalid)"),
    "part_valid": Field("bool", (), "part transform valid"),
    "part_residual_mm": Field("float32", (), "RMS of the transform applied to the part's own vertices, mm"),
}

ALL_FIELDS: dict[str, Field] = {**FRAME_FIELDS, **PAIR_FIELDS, **OPTIONAL_PAIR_FIELDS, **PART_FIELDS}


def _features(group) -> np.ndarray:
    """(N, 2) [velocity m/s (0 where the source has none), power or intensity]."""
    power = group["power"][()]
    vel = group["velocity"][()] if "velocity" in group else np.zeros_like(power)
    return np.stack([vel, power], axis=-1).astype(np.float32)


class ShardError(ValueError):
    """A shard or shard folder is missing, incomplete or of an unknown schema version."""


def shard_path(out_dir: Path, split: str, seq_id: str) -> Path:
    return Path(out_dir) / split / f"{seq_id}.h5"


def group_name(k: int) -> str:
    return f"{k:06d}"


def write_sequence_shard(path: Path, frames: dict[int, dict[str, np.ndarray]], attrs: dict) -> None:
    """Write one sequence atomically (``path.tmp`` then rename). ``frames`` maps K to its
    arrays (FRAME_FIELDS, plus PAIR/PART fields when K+1 exists) and ``"empty"``."""
    import h5py

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    all_fields = ALL_FIELDS
    with h5py.File(tmp, "w") as f:
        for k in sorted(frames):
            rec = frames[k]
            g = f.create_group(group_name(k))
            g.attrs["k"] = k
            g.attrs["empty"] = bool(rec.get("empty", False))
            g.attrs["has_flow"] = "flow" in rec
            if "name" in rec:
                g.attrs["name"] = str(rec["name"])
            for name, fld in all_fields.items():
                if name not in rec:
                    continue
                a = np.asarray(rec[name], dtype=fld.dtype)
                comp = dict(compression="gzip", compression_opts=1, shuffle=True) if a.size > 64 else {}
                g.create_dataset(name, data=a, **comp)
        for key, val in attrs.items():
            f.attrs[key] = json.dumps(val) if isinstance(val, (dict, list, tuple)) and key != "skeleton_parents" else val
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["complete"] = True
    os.replace(tmp, path)


def read_attrs(path: Path) -> dict:
    """File attributes of a shard, JSON-decoded where they were encoded."""
    import h5py

    with h5py.File(path, "r") as f:
        out = {}
        for k, v in f.attrs.items():
            if isinstance(v, str) and v[:1] in "[{":
                try:
                    v = json.loads(v)
                except json.JSONDecodeError:
                    pass
            out[k] = v.item() if isinstance(v, np.generic) else v
        return out


def is_complete(path: Path) -> bool:
    """True when ``path`` is a readable shard with the current schema that finished writing."""
    try:
        a = read_attrs(path)
    except Exception:
        return False
    return bool(a.get("complete", False)) and a.get("schema_version") == SCHEMA_VERSION


def shard_samples(path: Path, rel: str) -> list[dict]:
    """Index entries of one shard: every group with flow whose K+1 group exists."""
    import h5py

    out = []
    with h5py.File(path, "r") as f:
        split, seq = f.attrs["split"], f.attrs["sequence"]
        for name in sorted(f.keys()):
            g = f[name]
            if not g.attrs["has_flow"]:
                continue
            k = int(g.attrs["k"])
            nxt = group_name(k + 1)
            if nxt not in f:
                continue
            out.append({"split": str(split), "sequence": str(seq), "file": rel, "k": k,
                        "points": int(g["points"].shape[0]), "points_next": int(f[nxt]["points"].shape[0])})
    return out


def write_index(out_dir: Path, shard_files: list[Path]) -> dict:
    """Rebuild ``index.json`` from the given complete shards (atomically)."""
    out_dir = Path(out_dir)
    samples = []
    for p in sorted(shard_files):
        samples += shard_samples(p, str(p.relative_to(out_dir)))
    index = {"schema_version": SCHEMA_VERSION, "samples": samples,
             "splits": {s: sum(1 for x in samples if x["split"] == s) for s in sorted({x["split"] for x in samples})}}
    tmp = out_dir / (INDEX_FILE + ".tmp")
    tmp.write_text(json.dumps(index, indent=0))
    os.replace(tmp, out_dir / INDEX_FILE)
    return index


def load_index(out_dir: Path) -> dict:
    p = Path(out_dir) / INDEX_FILE
    if not p.is_file():
        raise ShardError(f"{out_dir}: no {INDEX_FILE}; is this a shard folder written by 'mmflow prepare'?")
    index = json.loads(p.read_text())
    if index.get("schema_version") != SCHEMA_VERSION:
        raise ShardError(f"{p}: shard schema version {index.get('schema_version')} is not supported "
                         f"(this package reads version {SCHEMA_VERSION}); re-run 'mmflow prepare'")
    return index


class ShardDataset:
    """Pair samples of a shard folder, optionally one split. ``len()`` and ``ds[i]``.

    A sample is a dict of numpy arrays: pc1 (N, 3), pc2 (M, 3), feat1 (N, 2) and
    feat2 (M, 2) as [velocity m/s, power], flow (N, 3), flow_valid (N,), prior_radial
    and prior_doppler (N, 3), part and part_coarse (N,), part_transforms (P, 4, 4),
    part_valid (P,), raw_index / raw_index2 (rows in the raw frames K and K+1) where the
    source has them, plus 'sequence' and 'k'. Files open lazily, once per process.
    """

    def __init__(self, out_dir: Path | str, split: str | None = None):
        self.out_dir = Path(out_dir)
        index = load_index(self.out_dir)
        self.samples = [s for s in index["samples"] if split is None or s["split"] == split]
        self.split = split
        self._files: dict[str, object] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self.samples)

    def _file(self, rel: str):
        import h5py

        if os.getpid() != self._pid:  # a forked worker must not share HDF5 handles
            self._files, self._pid = {}, os.getpid()
        f = self._files.get(rel)
        if f is None:
            path = self.out_dir / rel
            try:
                f = h5py.File(path, "r")
            except OSError as exc:
                raise ShardError(f"{path}: cannot open shard ({exc})") from None
            version = f.attrs.get("schema_version")
            if version != SCHEMA_VERSION:
                raise ShardError(f"{path}: shard schema version {version} is not supported (reads {SCHEMA_VERSION})")
            self._files[rel] = f
        return f

    def attrs(self, i: int = 0) -> dict:
        return read_attrs(self.out_dir / self.samples[i]["file"])

    @property
    def has_doppler(self) -> bool:
        """Whether the shards carry measured Doppler (velocity and prior_doppler)."""
        return bool(self.attrs().get("has_doppler", True)) if self.samples else False

    def __getitem__(self, i: int) -> dict:
        s = self.samples[i]
        f = self._file(s["file"])
        g, h = f[group_name(s["k"])], f[group_name(s["k"] + 1)]
        out = {"pc1": g["points"][()], "pc2": h["points"][()], "feat1": _features(g), "feat2": _features(h),
               "sequence": s["sequence"], "k": s["k"]}
        for name in ALL_FIELDS:
            if name not in ("points", "velocity", "power") and name in g:
                out[name] = g[name][()]
        if "raw_index" in h:
            out["raw_index2"] = h["raw_index"][()]
        return out

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files = {}
