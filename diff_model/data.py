"""Sampling, padding and batching of shard samples. One sampling function serves every
dataset: ``sample_or_pad``."""
from __future__ import annotations

import numpy as np
import torch

from mmflow_data.shards import ShardDataset, ShardError

PER_POINT_1 = ("pc1", "feat1", "flow", "flow_valid", "prior_radial", "prior_doppler")
PER_POINT_2 = ("pc2", "feat2")


def sample_or_pad(n: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``size`` points out of ``n``: a uniform subset without replacement when
    n >= size, else every point once plus random repeats."""
    if n <= 0:
        raise ValueError("cannot sample from an empty cloud")
    if n >= size:
        return np.sort(rng.choice(n, size=size, replace=False))
    return np.concatenate([np.arange(n), rng.integers(0, n, size - n)])


def open_split(shards, split: str | None) -> ShardDataset:
    ds = ShardDataset(shards, split)
    ds.samples = [s for s in ds.samples if s["points"] > 0 and s["points_next"] > 0]
    if len(ds) == 0:
        raise ShardError(f"{shards}: split '{split}' has no samples with points in both frames")
    return ds


class FixedSizePairs(torch.utils.data.Dataset):
    """Training view: each cloud sampled or padded to ``n_points``; deterministic in
    (seed, epoch, index), so runs and resumed runs see the same points."""

    def __init__(self, shards: ShardDataset, n_points: int, seed: int = 0, max_samples: int | None = None):
        self.shards = shards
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
        i1 = sample_or_pad(len(s["pc1"]), self.n_points, rng)
        i2 = sample_or_pad(len(s["pc2"]), self.n_points, rng)
        out = {k: torch.as_tensor(np.asarray(s[k])[i1]) for k in PER_POINT_1}
        out.update({k: torch.as_tensor(np.asarray(s[k])[i2]) for k in PER_POINT_2})
        for k in out:
            if out[k].dtype == torch.float64:
                out[k] = out[k].float()
        return out


def to_batch(sample: dict, device="cpu") -> dict:
    """A full, variable-size shard sample as a batch of one (evaluation); float32 tensors."""
    out = {}
    for k in PER_POINT_1 + PER_POINT_2:
        t = torch.as_tensor(np.asarray(sample[k]))
        out[k] = (t.float() if t.is_floating_point() else t).unsqueeze(0).to(device)
    return out
