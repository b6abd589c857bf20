"""The typed batch of scene-flow pairs that training, evaluation and the baselines pass
around: ``PairBatch``. A training batch is made by ``collate_pairs`` from
``data.FixedSizePairs`` items; an evaluation batch of one full, variable-size shard sample
by ``data.to_batch``.

Shapes: B pairs, N points of frame K (PC1), M points of frame K + 1 (PC2), W context
frames of a window with n points each. Coordinates are metres in the radar frame, flows
metres per frame.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from torch.utils.data import default_collate

#: Frame keys of a run of pairs (``win_key``, ``pair_key``): run id x this + frame K + o;
#: K + o stays far below it, so that a key's run is key // RUN_KEY_STRIDE.
RUN_KEY_STRIDE = 1 << 32


@dataclass(frozen=True)
class PairBatch:
    """A batch of pairs (frame K, frame K + 1), with their window where a model has one.
    A model's forward pass reads the clouds and features; training also needs the flow,
    its validity and the priors; every other field is for the models that use it.

    pc1 (B, N, 3) m: frame K's points; pc2 (B, M, 3) m: frame K + 1's.
    feat1 (B, N, 2), feat2 (B, M, 2): [radial velocity m/s, power dB], raw (the model
        normalises them, ``network.model_features``).
    flow (B, N, 3) m per frame: the ground-truth flow of frame K's points.
    flow_valid (B, N) bool: points with a ground-truth flow (padding repeats are valid;
        points the annotation could not place are not).
    prior_radial (B, N, 3) m per frame: the radial share of the ground truth (an oracle).
    prior_doppler (B, N, 3) m per frame: the measured Doppler prior (zero where the
        source has no Doppler, see ``data.require_prior``).
    index (B,) int64: which samples of the split these are, for error messages.
    part1 (B, N), part2 (B, M) int64: part labels of frames K and K + 1 (-1 none).
    win_pc (B, W, n, 3) m, win_feat (B, W, n, 2): the window's other frames;
    win_valid (B, W) bool: whether the sequence holds the frame; win_key (B, W) int64:
        the same key for the same frame of one run of pairs (-1 missing), so that it is
        encoded once; win_part (B, W, n) int64: their part labels (-1 none); pair_key (B,)
        int64: in a run, the key of each pair's own frame K, in the keys of ``win_key``
        (frame K + 1's is pair_key + 1).
    """

    pc1: torch.Tensor
    pc2: torch.Tensor
    feat1: torch.Tensor
    feat2: torch.Tensor
    flow: torch.Tensor | None = None
    flow_valid: torch.Tensor | None = None
    prior_radial: torch.Tensor | None = None
    prior_doppler: torch.Tensor | None = None
    index: torch.Tensor | None = None
    part1: torch.Tensor | None = None
    part2: torch.Tensor | None = None
    win_pc: torch.Tensor | None = None
    win_feat: torch.Tensor | None = None
    win_valid: torch.Tensor | None = None
    win_key: torch.Tensor | None = None
    win_part: torch.Tensor | None = None
    pair_key: torch.Tensor | None = None

    @property
    def size(self) -> int:
        """B, the number of pairs."""
        return self.pc1.shape[0]

    @property
    def has_labels(self) -> bool:
        """Whether the batch carries the part labels of frames K and K + 1."""
        return self.part1 is not None and self.part2 is not None

    def to(self, device: str | torch.device, non_blocking: bool = False) -> PairBatch:
        """The batch on ``device``; ``index`` stays where it is (it names samples)."""
        moved = {
            f.name: getattr(self, f.name).to(device, non_blocking=non_blocking)
            for f in fields(self)
            if f.name != "index" and getattr(self, f.name) is not None
        }
        return replace(self, **moved)

    def pin_memory(self) -> PairBatch:
        """The batch in page-locked memory (the DataLoader's ``pin_memory`` calls this)."""
        present = {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}
        return replace(self, **{k: v.pin_memory() for k, v in present.items()})


def collate_pairs(items: list[dict]) -> PairBatch:
    """``FixedSizePairs`` items (dicts of one pair's tensors) stacked into a PairBatch;
    every item must carry the same fields."""
    return PairBatch(**default_collate(items))
