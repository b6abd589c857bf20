"""The paper recipe's settings on a real mmBody download."""

from __future__ import annotations

from dataclasses import dataclass, replace

from diff_model.config import RunOptions, TrainConfig
from mmflow_data.annotate import AnnotateConfig
from mmflow_data.prepare import PrepareConfig


@dataclass(frozen=True)
class MmBodyPlan:
    """The paper recipe's settings: the training ``config`` (and ``epochs``, None: the
    config's), the shard ``split``, parallel prepare ``workers``, the measured prior's
    frame rate ``fps`` (C) and ``doppler_sign`` (sigma), the ODE ``steps`` at evaluation,
    the ``device``, and the ground truth's rules (``flow_rule``, ``label_rule``; the
    surface rules need the ``body_model``'s triangles)."""

    config: str = "paper"
    split: str = "paper"
    epochs: int | None = None
    workers: int = 1
    fps: float = PrepareConfig.fps
    doppler_sign: float = PrepareConfig.doppler_sign
    steps: int = TrainConfig.steps
    device: str = RunOptions.device
    flow_rule: str = AnnotateConfig.flow
    label_rule: str = AnnotateConfig.labels
    body_model: str | None = None

    def prepare_config(self) -> PrepareConfig:
        """How the recipe prepares its shards: its Doppler settings, split, ground-truth rules and body model."""
        annotate = replace(AnnotateConfig(), flow=self.flow_rule, labels=self.label_rule)
        return PrepareConfig(
            annotate=annotate,
            fps=self.fps,
            doppler_sign=self.doppler_sign,
            split=self.split,
            body_model=self.body_model,
        )


PLAN = MmBodyPlan()
