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
from .shards import FRAMES_GROUP, ShardError, hdf5_bytes, version_fault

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

    def fill(f) -> None:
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

    return atomic_write(Path(path), hdf5_bytes(fill))


#: Datasets every predictions file holds (the spread, times and past frames are optional).
REQUIRED_DATASETS = (
    "files/name",
    "files/fingerprint",
    "pairs/sequence",
    "pairs/k",
    "pairs/offset",
    "pairs/frame_points",
    "rows/row",
    "rows/flow",
)
#: The per-pair datasets read into the pair table.
PAIR_TABLE = ("pairs/k", "pairs/offset", "pairs/frame_points", "pairs/time_ms", "pairs/past_frames")


def _integers(a: np.ndarray) -> bool:
    return a.dtype.kind in "iu"


def layout_fault(seqs: list[str], table: dict, rows: dict, samples: int) -> str | None:
    """What is wrong with a predictions file's arrays, in a few words, or None: every
    dataset of its dtype and shape, the pair table consistent with the rows (offsets from
    0, increasing, ending at R), each row inside its frame and listed once in its pair,
    flow finite, a spread finite and >= 0, one entry per pair."""
    ks, offset, points, row, flow = (
        table["pairs/k"],
        table["pairs/offset"],
        table["pairs/frame_points"],
        rows["row"],
        rows["flow"],
    )
    P = len(seqs)
    for name, a in (("pairs/k", ks), ("pairs/frame_points", points), ("pairs/offset", offset), ("rows/row", row)):
        if a.ndim != 1 or not _integers(a):
            return f"{name} is not a list of integers"
    if len(ks) != P or len(points) != P or len(offset) != P + 1:
        return "its pair table's columns differ in length"
    if flow.ndim != 2 or flow.shape[1] != 3 or flow.dtype.kind != "f":
        return f"rows/flow is shaped {flow.shape} of {flow.dtype}, not (R, 3) floats"
    if len(row) != len(flow) or (P and (offset[0] != 0 or offset[-1] != len(flow))) or np.any(np.diff(offset) < 0):
        return "its pair offsets do not run from 0 up to the number of rows"
    if (ks < 0).any() or (points < 0).any() or len(set(zip(seqs, ks.tolist()))) != P:
        return "its pairs are not each named once by a frame K >= 0"
    owner = np.repeat(np.arange(P), np.diff(offset))
    if (row >= points[owner]).any():
        return "a row index lies beyond its frame"
    if len(np.unique(owner.astype(np.int64) * (int(points.max(initial=0)) + 1) + row)) != len(row):
        return "a row is listed twice in one pair"
    if not np.isfinite(flow).all():
        return "its flow holds NaN or inf"
    spread = rows.get("spread")
    if spread is not None:
        if spread.shape != flow.shape or spread.dtype.kind != "f":
            return f"rows/spread is shaped {spread.shape} of {spread.dtype}, not as rows/flow"
        if not (np.isfinite(spread) & (spread >= 0)).all():
            return "its spread holds NaN, inf or a negative value"
    elif samples > 1:
        return f"it names {samples} samples but holds no spread"
    for name, check in (
        ("pairs/time_ms", lambda t: np.isfinite(t) & (t >= 0)),
        ("pairs/past_frames", lambda n: n >= 0),
    ):
        a = table.get(name)
        if a is not None and (a.shape != (P,) or a.dtype.kind not in "iuf" or not check(a).all()):
            return f"{name} is not one value >= 0 per pair"
    return None


class Predictions:
    """A predictions file, read whole: ``info``, ``files`` (name -> fingerprint) and
    ``pair(sequence, k)`` -> PairPrediction or None."""

    def __init__(self, path: Path):
        self.path = Path(path)
        try:
            with h5py.File(self.path, "r") as f:
                self.info = self._info(f)
                missing = [name for name in REQUIRED_DATASETS if name not in f]
                if missing:
                    raise PredictionsError(f"{self.path}: damaged predictions file (no dataset {missing[0]})")
                self.files = dict(zip(_strings(f["files/name"]), _strings(f["files/fingerprint"])))
                seqs = _strings(f["pairs/sequence"])
                table = {name: f[name][()] for name in PAIR_TABLE if name in f}
                rows = {name: f[f"rows/{name}"][()] for name in ("row", "flow", "spread") if f"rows/{name}" in f}
        except (OSError, KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, UserError):
                raise
            raise PredictionsError(f"{self.path}: not a readable predictions file ({exc})") from None
        fault = layout_fault(seqs, table, rows, self.info.samples)
        if fault:
            raise PredictionsError(f"{self.path}: damaged predictions file ({fault})")
        ks, offset, points = table["pairs/k"], table["pairs/offset"], table["pairs/frame_points"]
        self._rows, self._times, self._past = rows, table.get("pairs/time_ms"), table.get("pairs/past_frames")
        self._index = {(s, int(k)): i for i, (s, k) in enumerate(zip(seqs, ks))}
        self._where = {
            (s, int(k)): (int(offset[i]), int(offset[i + 1]), int(points[i])) for i, (s, k) in enumerate(zip(seqs, ks))
        }

    def _info(self, f) -> PredictionsInfo:
        """The file's attributes, checked: its kind, a schema version this package reads,
        and every field of the type it has."""
        if f.attrs.get("kind") != KIND:
            raise PredictionsError(f"{self.path}: not a predictions file (written by 'diff-model predict')")
        fault = version_fault(f.attrs.get("schema_version"), "predictions", (SCHEMA_VERSION,), "predict again")
        if fault:
            raise PredictionsError(f"{self.path}: {fault}")
        fields = {}
        for name, default in ((k, v.default) for k, v in PredictionsInfo.__dataclass_fields__.items()):
            if name not in f.attrs:
                continue
            value = f.attrs[name]
            if isinstance(default, int):
                if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0:
                    shown = _shown(value)
                    raise PredictionsError(f"{self.path}: damaged predictions file ({name} {shown} is not a count)")
                value = int(value)
            else:
                value = value.decode() if isinstance(value, bytes) else str(value)
            fields[name] = value
        if "method" not in fields:
            raise PredictionsError(f"{self.path}: damaged predictions file (it names no method)")
        return PredictionsInfo(**fields)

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


def _shown(value) -> str:
    """An attribute as a line shows it: numpy scalars as plain numbers, text quoted."""
    value = value.item() if isinstance(value, np.generic) else value
    return repr(value.decode() if isinstance(value, bytes) else value)


def _strings(ds) -> list[str]:
    return [v.decode() if isinstance(v, bytes) else str(v) for v in ds[()]]
