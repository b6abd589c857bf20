"""Sampling, padding and batching of shard samples. One sampling function serves every
dataset: ``sample_or_pad``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from diff_model.data.batch import RUN_KEY_STRIDE, PairBatch
from mmflow_data.arbe import FRAME_RATE_HZ
from mmflow_data.shards import ShardDataset, ShardError
from mmflow_data.skeleton import mirror_permutation

PER_POINT_1 = ("pc1", "feat1", "flow", "flow_valid", "prior_radial", "prior_doppler")
PER_POINT_2 = ("pc2", "feat2")
VECTORS = ("pc1", "pc2", "flow", "prior_radial", "prior_doppler")


def random_radar_symmetry(rng: np.random.Generator, max_yaw_rad: float = np.pi / 6) -> np.ndarray:
    """A (3, 3) map that keeps the radar's geometry: a turn about the vertical axis through
    the radar and, half of the time, a left-right mirror. Ranges, line-of-sight
    directions and so radial velocities are unchanged by it."""
    yaw = rng.uniform(-max_yaw_rad, max_yaw_rad)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    if rng.random() < 0.5:
        R = R @ np.diag([-1.0, 1.0, 1.0])
    return R


def _field(sample: dict, key: str) -> np.ndarray:
    """A per-point field; a source without Doppler (milliFlow) has a zero prior_doppler,
    which training and evaluation refuse to use as a prior (see ``require_prior``)."""
    if key == "prior_doppler" and key not in sample:
        return np.zeros_like(sample["pc1"])
    return sample[key]


def require_prior(shards: ShardDataset, prior: str) -> None:
    """A clear error when the 'doppler' prior is asked of shards without Doppler."""
    if prior == "doppler" and not shards.has_doppler:
        raise ShardError(
            f"{shards.out_dir}: these shards carry no Doppler measurement; "
            "use prior 'radial_gt' (an oracle at test time) or 'gaussian'"
        )


def sample_or_pad(n: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``size`` points out of ``n``: a uniform subset without replacement when
    n >= size, else every point once plus random repeats."""
    if n <= 0:
        raise ValueError("cannot sample from an empty cloud")
    if n >= size:
        return np.sort(rng.choice(n, size=size, replace=False))
    return np.concatenate([np.arange(n), rng.integers(0, n, size - n)])


#: Training keeps the decoded shards of its split in memory when their files add up to at
#: most this many bytes on disk (gzip level 1 inflates them about 2-3x): on the 2-core
#: machine an HDF5 read of a pair costs about 8 ms, a third of a cpu-config training step.
IN_MEMORY_LIMIT_BYTES = 1 << 30


def split_bytes(shards, split: str | None) -> int:
    """Bytes on disk of the shard files that hold ``split``'s samples."""
    ds = ShardDataset(shards, split)
    return sum((Path(shards) / f).stat().st_size for f in {s["file"] for s in ds.samples})


def open_split(
    shards, split: str | None, in_memory: bool = False, window_offsets: tuple[int, ...] = ()
) -> ShardDataset:
    """The samples of ``split`` with points in both frames; ShardError when there are none.
    ``window_offsets``: the frames K + o each sample also carries (``ShardDataset``)."""
    ds = ShardDataset(shards, split, in_memory=in_memory, window_offsets=window_offsets)
    if split is not None and split not in ds.splits:
        held = ", ".join(f"{name} ({pairs} pairs)" for name, pairs in ds.splits.items()) or "none"
        raise ShardError(f"{shards}: has no split '{split}' (its splits: {held})")
    ds.check_index()  # the counts below are the files' own
    ds.samples = [s for s in ds.samples if s["points"] > 0 and s["points_next"] > 0]
    if len(ds) == 0:
        raise ShardError(f"{shards}: split '{split}' has no samples with points in both frames")
    return ds


def data_frame_rate(shards) -> float:
    """The frames per second of a shard folder's recordings (its shards' ``fps``
    attribute), or the Arbe radar's where a shard does not say."""
    ds = ShardDataset(shards)
    return float(ds.attrs().fps or FRAME_RATE_HZ) if ds.samples else FRAME_RATE_HZ


def pair_runs(samples: list[dict], length: int) -> np.ndarray:
    """The run (N,) of every index sample: runs are ``length`` pairs of one shard file
    with consecutive K at most (a gap in K, a new file or a full run starts the next),
    numbered in the order of (file, K). A batch of one run shares its window's frames."""
    order = sorted(range(len(samples)), key=lambda i: (samples[i]["file"], samples[i]["k"]))
    run = np.zeros(len(samples), np.int64)
    current, size, prev = -1, 0, None
    for i in order:
        s = samples[i]
        if prev is None or s["file"] != prev["file"] or s["k"] != prev["k"] + 1 or size == length:
            current, size = current + 1, 0
        run[i], size, prev = current, size + 1, s
    return run


class RunBatches(torch.utils.data.Sampler):
    """Batches of ``per_batch`` whole runs (``pair_runs``) each, in a seeded order per
    epoch; with ``world`` > 1, rank ``rank`` takes every world-th run of that order, the
    order cut to a multiple of ``world`` so that every rank takes as many steps (DDP waits
    for all)."""

    def __init__(self, runs: np.ndarray, seed: int, epoch: int, rank: int = 0, world: int = 1, per_batch: int = 1):
        self.seed, self.epoch, self.rank, self.world, self.per_batch = seed, epoch, rank, world, per_batch
        _, inverse = np.unique(runs, return_inverse=True)
        order = np.argsort(inverse, kind="stable")  # the sample indices grouped by run, in index order
        self.members = np.split(order, np.cumsum(np.bincount(inverse))[:-1])  # run j (the j-th id) -> its samples

    def __iter__(self):
        order = np.random.default_rng([self.seed, self.epoch, RUN_ORDER_SALT]).permutation(len(self.members))
        order = order[: len(order) - len(order) % self.world][self.rank :: self.world]
        groups = [order[i : i + self.per_batch] for i in range(0, len(order), self.per_batch)]
        return iter([np.concatenate([self.members[j] for j in g]).tolist() for g in groups])

    def __len__(self) -> int:
        return -(-(len(self.members) // self.world) // self.per_batch)


#: Seed salts that keep the random streams of runs apart from the per-pair ones.
RUN_ORDER_SALT, RUN_SAMPLE_SALT = 7919, 104729


class FixedSizePairs(torch.utils.data.Dataset):
    """Training view: each cloud sampled or padded to ``n_points``; deterministic in
    (seed, epoch, index), so runs and resumed runs see the same points. Each item carries
    its sample's index (``index``, a 0-d int64 tensor), which errors name. With ``runs``
    (``pair_runs``) the pairs of one run share their augmentation and each window frame's
    points, and carry ``win_key`` (W,): the same key for the same frame of one run, so that
    the model encodes it once (-1 where the frame is missing), and ``pair_key`` (0-d): the
    key of the pair's own frame K (frame K + 1's is ``pair_key`` + 1), whose points, like
    frame K + 1's, are then drawn as a window frame's are (so that a frame that is another
    pair's source or target need not be encoded again)."""

    def __init__(
        self,
        shards: ShardDataset,
        n_points: int,
        seed: int = 0,
        max_samples: int | None = None,
        augment: bool = False,
        window_offsets: tuple[int, ...] = (1,),
        labels: bool = False,
        runs: np.ndarray | None = None,
    ):
        """``window_offsets`` other than (1,) add the window's other frames and
        ``labels`` the part labels of frames K and K + 1 (see ``window_arrays``)."""
        self.context = context_offsets(window_offsets)
        self.labels = labels
        self.shards = shards.with_window(sorted(set(window_offsets) | {1})) if self.context or labels else shards
        self.runs = runs
        # a mirrored body's left parts are its right ones: the labels swap with the mirror
        self.mirror_parts = mirror_permutation(shards.attrs().part_names) if labels and len(shards) else None
        self.augment = augment
        self.n_points = n_points
        self.seed = seed
        self.epoch = 0
        self.length = len(shards) if max_samples is None else min(len(shards), max_samples)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> dict:
        s = self.shards[i]
        rng = np.random.default_rng([self.seed, self.epoch, i])
        run = None if self.runs is None else int(self.runs[i])
        # in a run, frames K and K + 1 are drawn as its window frames are (``window_arrays``):
        # the same points for every pair of the run that holds the frame, in any role
        k = int(s["k"])
        source_rng = rng if run is None else run_frame_rng(self.seed, self.epoch, run, k)
        target_rng = rng if run is None else run_frame_rng(self.seed, self.epoch, run, k + 1)
        i1 = sample_or_pad(len(s["pc1"]), self.n_points, source_rng)
        i2 = sample_or_pad(len(s["pc2"]), self.n_points, target_rng)
        arrays = {k: np.asarray(_field(s, k))[i1] for k in PER_POINT_1}
        arrays.update({k: np.asarray(s[k])[i2] for k in PER_POINT_2})
        if run is not None:
            arrays["pair_key"] = np.int64(run * RUN_KEY_STRIDE + k)  # frame K + 1's key is this + 1
        turn = rng if run is None else np.random.default_rng([self.seed, self.epoch, RUN_SAMPLE_SALT, run])
        R = random_radar_symmetry(turn) if self.augment else None  # drawn before the window: the pair keeps its turn
        if self.context or self.labels:
            arrays.update(
                window_arrays(
                    s,
                    self.context,
                    self.labels,
                    i1,
                    i2,
                    self.n_points,
                    rng,
                    None if run is None else (self.seed, self.epoch, run),
                )
            )
        if R is not None:
            for k in VECTORS + (("win_pc",) if self.context else ()):
                arrays[k] = arrays[k] @ R.T
            if self.mirror_parts is not None and np.linalg.det(R) < 0:
                for k in ("part1", "part2", "win_part"):
                    if k in arrays:
                        arrays[k] = np.where(arrays[k] >= 0, self.mirror_parts[np.maximum(arrays[k], 0)], arrays[k])
        out = {k: torch.as_tensor(v) for k, v in arrays.items()}
        for k in out:
            if out[k].dtype == torch.float64:
                out[k] = out[k].float()
        out["index"] = torch.tensor(i)  # which sample this is, for error messages
        return out


def run_frame_rng(seed: int, epoch: int, run: int, k: int) -> np.random.Generator:
    """The generator that draws frame K's points in run ``run`` of an epoch: one per frame
    of a run, whichever pair asks for the frame."""
    return np.random.default_rng([seed, epoch, RUN_SAMPLE_SALT, run, k])


def context_offsets(window_offsets) -> tuple[int, ...]:
    """The window's frames besides the pair's two, ascending: every offset but 1."""
    return tuple(sorted(o for o in window_offsets if o != 1))


def window_arrays(
    sample: dict,
    context: tuple[int, ...],
    labels: bool,
    i1: np.ndarray,
    i2: np.ndarray,
    n_points: int,
    rng: np.random.Generator,
    run: tuple[int, int, int] | None = None,
) -> dict:
    """The training arrays of a window, each frame sampled or padded to ``n_points``
    (drawn after the pair's own two, so that a pair's points do not depend on its
    window): win_pc (W, n, 3) m, win_feat (W, n, 2), win_valid (W,) for the ``context``
    offsets (a frame the sequence lacks is frame K's points, marked invalid); with
    ``labels``, part1 (n,) and part2 (n,), and win_part (W, n) (-1 where invalid). With
    ``run`` (seed, epoch, run id), a frame's points are drawn from its run and its K alone,
    the same for every pair of the run, and ``win_key`` (W,) names it."""
    window = sample["window"]
    if labels and ("part" not in sample or "part" not in window.get(1, {})):
        raise ShardError(
            f"{sample['sequence']} pair {sample['k']}: the shards carry no part labels for frames "
            "K and K + 1; the segmentation head needs them (model.parts > 0)"
        )
    out = {}
    if labels:
        out["part1"] = np.asarray(sample["part"], np.int64)[i1]
        out["part2"] = np.asarray(window[1]["part"], np.int64)[i2]
    if not context:
        return out
    pcs, feats, parts, valid, keys = [], [], [], [], []
    for o in context:
        fr = window.get(o)
        if fr is None:
            pcs.append(np.asarray(sample["pc1"])[i1])
            feats.append(np.asarray(sample["feat1"])[i1])
            parts.append(np.full(n_points, -1, np.int64))
            valid.append(False)
            keys.append(-1)
            continue
        k = int(sample["k"]) + o
        keys.append(-1 if run is None else run[2] * RUN_KEY_STRIDE + k)
        frame_rng = rng if run is None else run_frame_rng(*run, k)
        idx = sample_or_pad(len(fr["points"]), n_points, frame_rng)
        pcs.append(fr["points"][idx])
        feats.append(fr["feat"][idx])
        parts.append(np.asarray(fr["part"], np.int64)[idx] if "part" in fr else np.full(n_points, -1, np.int64))
        valid.append(True)
    out.update(win_pc=np.stack(pcs), win_feat=np.stack(feats), win_valid=np.array(valid))
    if run is not None:
        out["win_key"] = np.array(keys, np.int64)
    if labels:
        out["win_part"] = np.stack(parts)
    return out


def to_batch(sample: dict, device="cpu") -> PairBatch:
    """A full, variable-size shard sample as a batch of one (evaluation); float32 tensors."""
    out = {}
    for k in PER_POINT_1 + PER_POINT_2:
        t = torch.as_tensor(np.asarray(_field(sample, k)))
        out[k] = (t.float() if t.is_floating_point() else t).unsqueeze(0).to(device)
    return PairBatch(**out)
