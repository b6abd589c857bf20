"""The optimiser and its schedule: AdamW with a cosine learning rate over samples seen, so that a
resume with another number of processes keeps its place."""

from __future__ import annotations

import math

import torch

from diff_model.config import TrainConfig


def cosine_lr(base_lr: float, samples_seen: int, total_samples: int) -> float:
    """The learning rate after ``samples_seen`` of ``total_samples``:
    base_lr * (1 + cos(pi * min(seen, total) / total)) / 2.

    It depends on samples, not steps, so a resume with another world size keeps its
    place. Extending a run (more epochs on resume) recomputes it over the new total from
    the samples already seen, as if the run had been planned that long from the start:
    the rate rises at the extension, then decays to zero at the new end."""
    frac = min(samples_seen, total_samples) / max(total_samples, 1)
    return base_lr * 0.5 * (1.0 + math.cos(math.pi * frac))


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    """AdamW, as the fused single-kernel implementation where this torch has it for the
    parameters' device (one pass per step instead of a handful of ops per parameter)."""
    try:
        return torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
