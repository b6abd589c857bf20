"""The paper recipe's settings on a real mmBody download."""

from __future__ import annotations

from dataclasses import dataclass

from diff_model.config import RunOptions, TrainConfig
from mmflow_data.prepare import PrepareConfig


@dataclass(frozen=True)
class MmBodyPlan:
    """The paper recipe's settings: the training ``config`` (and ``epochs``, None: the
    config's), the shard ``split``, parallel prepare ``workers``, the measured prior's
    frame rate ``fps`` (C) and ``doppler_sign`` (sigma), the ODE ``steps`` at evaluation
    and the ``device``."""

    config: str = "paper"
    split: str = "paper"
    epochs: int | None = None
    workers: int = 1
    fps: float = PrepareConfig.fps
    doppler_sign: float = PrepareConfig.doppler_sign
    steps: int = TrainConfig.steps
    device: str = RunOptions.device


PLAN = MmBodyPlan()
