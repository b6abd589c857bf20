"""The predictions file: one model's flow for every pair of a shard set (or of one split
of it), in one HDF5 file beside the shards it was made from.

Layout (every length in metres per frame, like the shards' flow)::

    /                     attrs: kind, schema_version, units, method, checkpoint, protocol,
                                 latency_frames, prior, steps, samples, split, shard_root, created
    /files/name           (F,) str     shard files (paths relative to the shard root)
    /files/fingerprint    (F,) str     ``shard_fingerprint`` of each, when predicted
    /pairs/sequence       (P,) str     the pair's sequence id
    /pairs/k              (P,) int64   frame K of the pair K -> K + 1
    /pairs/offset         (P + 1,)     pair p owns rows offset[p]:offset[p + 1]
    /pairs/frame_points   (P,) int64   frame K's point count in the shard
    /rows/row             (R,) uint32  the frame K row (of the shard) each prediction is for
    /rows/flow            (R, 3) f64   predicted flow, as the model gave it
    /rows/spread          (R, 3) f32   per-axis standard deviation of K samples (samples > 1 only)

A file is refused for any other shard set: its fingerprints name the exact shard files
(their creation stamp and frame tables) it was predicted on.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import h5py
import numpy as np

from .errors import UserError
from .files import atomic_write
from .shards import FRAMES_GROUP, ShardError

KIND = "mmflow predictions"
SCHEMA_VERSION = 1
UNITS = "m per frame"


class PredictionsError(UserError):
    """A predictions file that cannot be read, or that belongs to other shards."""


@dataclass(frozen=True)
class PredictionsInfo:
    """What made a predictions file: the model and how it was run."""

    method: str
    checkpoint: str = ""
    protocol: str = "pair"  # "pair" (two frames), "causal" or "centred <n> future frames"
    latency_frames: int = 0  # future frames a prediction waits for (0 for pair and causal)
    prior: str = ""
    steps: int = 0
    samples: int = 1
    split: str = ""
    shard_root: str = ""
    created: str = field(default_factory=lambda: datetime.now(timezone.utc).isoformat(timespec="seconds"))
    device: str = ""  # where the pairs were predicted ('cpu', 'cuda:0'); '' in files without timings
    threads: int = 0  # the CPU threads torch used (0: not recorded)
    batch: int = 0  # pairs predicted at once (0: not recorded)


@dataclass
class PairPrediction:
    """One pair's prediction: ``row`` (n,) frame K rows, ``flow`` (n, 3) m per frame,
    ``spread`` (n, 3) m or None, and the time (ms) its prediction took, where measured."""

    sequence: str
    k: int
    frame_points: int
    row: np.ndarray
    flow: np.ndarray
    spread: np.ndarray | None = None
    time_ms: float | None = None  # the pair's prediction time, as measured by 'diff-model predict'
    past_frames: int | None = None  # past frames a temporal model's window held for it (None: no window)


def shard_fingerprint(path: Path) -> str:
    """A short digest of one shard file: its creation stamp and frame table (K and row
    offsets), so that a re-prepared or different shard never passes as this one."""
    try:
        with h5py.File(path, "r") as f:
            g = f[FRAMES_GROUP]
            digest = hashlib.sha256(str(f.attrs.get("created", "")).encode())
            digest.update(np.ascontiguousarray(g["k"][()], np.int64).tobytes())
            digest.update(np.ascontiguousarray(g["offset"][()], np.int64).tobytes())
    except (OSError, KeyError) as exc:
        raise ShardError(f"{path}: cannot read its frame table ({exc})") from None
    return digest.hexdigest()[:16]


def write_predictions(path: Path, info: PredictionsInfo, files: dict[str, str], pairs: list[PairPrediction]):
    """Write the predictions atomically; ``files``: shard file (relative) -> fingerprint."""
    for p in pairs:
        if not (np.isfinite(p.flow).all() and (p.spread is None or np.isfinite(p.spread).all())):
            raise PredictionsError(f"{p.sequence} pair ({p.k}, {p.k + 1}): the prediction holds NaN or inf")
    with_spread = bool(pairs) and all(p.spread is not None for p in pairs)
    counts = np.array([len(p.row) for p in pairs], np.int64)
    stacked = {
        "row": np.concatenate([p.row for p in pairs]).astype(np.uint32) if pairs else np.zeros(0, np.uint32),
        "flow": np.concatenate([p.flow for p in pairs]).astype(np.float64) if pairs else np.zeros((0, 3)),
    }
    if with_spread:
        stacked["spread"] = np.concatenate([p.spread for p in pairs]).astype(np.float32)

    def fill(tmp: Path) -> None:
        with h5py.File(tmp, "w") as f:
            f.attrs.update(kind=KIND, schema_version=SCHEMA_VERSION, units=UNITS, **asdict(info))
            text = h5py.string_dtype()
            f.create_dataset("files/name", data=np.array(list(files), dtype=object), dtype=text)
            f.create_dataset("files/fingerprint", data=np.array(list(files.values()), dtype=object), dtype=text)
            f.create_dataset("pairs/sequence", data=np.array([p.sequence for p in pairs], dtype=object), dtype=text)
            f.create_dataset("pairs/k", data=np.array([p.k for p in pairs], np.int64))
            f.create_dataset("pairs/offset", data=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))
            f.create_dataset("pairs/frame_points", data=np.array([p.frame_points for p in pairs], np.int64))
            if pairs and all(p.time_ms is not None for p in pairs):
                times = f.create_dataset("pairs/time_ms", data=np.array([p.time_ms for p in pairs], np.float64))
                times.attrs["units"] = "ms"
            if pairs and all(p.past_frames is not None for p in pairs):
                f.create_dataset("pairs/past_frames", data=np.array([p.past_frames for p in pairs], np.int64))
            for name, values in stacked.items():
                ds = f.create_dataset(f"rows/{name}", data=values, compression="gzip", compression_opts=4)
                ds.attrs["units"] = "1" if name == "row" else "m per frame" if name == "flow" else "m"

    return atomic_write(Path(path), fill)


class Predictions:
    """A predictions file, read whole: ``info``, ``files`` (name -> fingerprint) and
    ``pair(sequence, k)`` -> PairPrediction or None."""

    def __init__(self, path: Path):
        self.path = Path(path)
        try:
            with h5py.File(self.path, "r") as f:
                if f.attrs.get("kind") != KIND:
                    raise PredictionsError(f"{self.path}: not a predictions file (written by 'diff-model predict')")
                if f.attrs.get("schema_version") != SCHEMA_VERSION:
                    raise PredictionsError(
                        f"{self.path}: predictions schema version {f.attrs.get('schema_version')} is not "
                        f"supported (reads {SCHEMA_VERSION})"
                    )
                names = {k: str(v) for k, v in f.attrs.items() if k in PredictionsInfo.__dataclass_fields__}
                ints = ("latency_frames", "steps", "samples", "threads", "batch")
                self.info = PredictionsInfo(**{k: int(v) if k in ints else v for k, v in names.items()})
                self.files = dict(zip(_strings(f["files/name"]), _strings(f["files/fingerprint"])))
                seqs, ks = _strings(f["pairs/sequence"]), f["pairs/k"][()]
                offset, points = f["pairs/offset"][()], f["pairs/frame_points"][()]
                times = f["pairs/time_ms"][()] if "pairs/time_ms" in f else None
                past = f["pairs/past_frames"][()] if "pairs/past_frames" in f else None
                rows = {name: f[f"rows/{name}"][()] for name in ("row", "flow", "spread") if f"rows/{name}" in f}
        except (OSError, KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, UserError):
                raise
            raise PredictionsError(f"{self.path}: not a readable predictions file ({exc})") from None
        if len(offset) != len(ks) + 1 or len(seqs) != len(ks) or offset[-1] != len(rows["flow"]):
            raise PredictionsError(f"{self.path}: damaged predictions file (its pair table does not match its rows)")
        if not np.isfinite(rows["flow"]).all():
            raise PredictionsError(f"{self.path}: its flow holds NaN or inf")
        if times is not None and (times.shape != ks.shape or not (np.isfinite(times) & (times >= 0)).all()):
            raise PredictionsError(f"{self.path}: damaged predictions file (pairs/time_ms is not a time per pair)")
        if past is not None and (past.shape != ks.shape or not (past >= 0).all()):
            raise PredictionsError(f"{self.path}: damaged predictions file (pairs/past_frames is not a count per pair)")
        self._rows, self._times, self._past = rows, times, past
        self._index = {(s, int(k)): i for i, (s, k) in enumerate(zip(seqs, ks))}
        self._where = {
            (s, int(k)): (int(offset[i]), int(offset[i + 1]), int(points[i])) for i, (s, k) in enumerate(zip(seqs, ks))
        }

    def __len__(self) -> int:
        return len(self._where)

    def pair(self, sequence: str, k: int) -> PairPrediction | None:
        where = self._where.get((sequence, int(k)))
        if where is None:
            return None
        s, e, n = where
        spread = self._rows.get("spread")
        return PairPrediction(
            sequence,
            int(k),
            n,
            self._rows["row"][s:e],
            self._rows["flow"][s:e],
            None if spread is None else spread[s:e],
            None if self._times is None else float(self._times[self._index[(sequence, int(k))]]),
            None if self._past is None else int(self._past[self._index[(sequence, int(k))]]),
        )

    def check_files(self, shard_root: Path, files) -> None:
        """PredictionsError unless this file was predicted on each of the shard ``files``
        (paths relative to ``shard_root``) as they are now."""
        for rel in sorted(files):
            held = self.files.get(rel)
            if held is None:
                raise PredictionsError(f"{self.path}: has no prediction for shard {rel} (made for other shards?)")
            if held != shard_fingerprint(Path(shard_root) / rel):
                raise PredictionsError(
                    f"{self.path}: was made from another version of shard {rel} (its fingerprint differs); "
                    "predict again on these shards"
                )

    def check_against(self, shard_root: Path, samples: list[dict]) -> None:
        """PredictionsError unless every pair of ``samples`` (index entries of the shards in
        ``shard_root``) is in this file and was predicted on these very shard files."""
        self.check_files(shard_root, {s["file"] for s in samples})
        for s in samples:
            got = self.pair(s["sequence"], s["k"])
            if got is None:
                raise PredictionsError(f"{self.path}: misses pair ({s['k']}, {s['k'] + 1}) of {s['sequence']}")
            if got.frame_points != s["points"]:
                raise PredictionsError(
                    f"{self.path}: pair ({s['k']}, {s['k'] + 1}) of {s['sequence']} was predicted on "
                    f"{got.frame_points} points, the shard has {s['points']}"
                )


def frame_flow(pred: PairPrediction) -> np.ndarray:
    """The prediction on all of frame K's rows, (frame_points, 3) metres; NaN on rows that
    were not predicted (a cloud cut to the evaluation's point limit)."""
    out = np.full((pred.frame_points, 3), np.nan, np.float32)
    out[pred.row] = pred.flow
    return out


def _strings(ds) -> list[str]:
    return [v.decode() if isinstance(v, bytes) else str(v) for v in ds[()]]
