"""The trainable methods behind one registry: for each name of ``config.METHOD_NAMES``,
how to build its model, its training loss and its predictor. Training and evaluation
look methods up here instead of branching on the name."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from diff_model.config import METHOD_NAMES, TrainConfig
from diff_model.data.batch import PairBatch
from diff_model.flow_matching import LossTerms, flow_matching_terms
from diff_model.model.flot import FLOT, flot_loss
from diff_model.model.network import DiFF
from diff_model.model.temporal import TemporalDiFF
from diff_model.predict.predictors import DiFFPredictor, FLOTPredictor, TemporalPredictor
from mmflow_data.arbe import FRAME_RATE_HZ
from mmflow_data.errors import UserError


@dataclass(frozen=True)
class Method:
    """build(cfg) -> nn.Module; loss(net, batch, cfg, generator) -> ``LossTerms``;
    predictor(model, cfg, prior, steps, device, fps_hz) -> a ``Predictor`` (``fps_hz``: the
    data's frame rate, which a centred window's name turns its latency into ms by);
    uses_prior: whether training starts from ``cfg.prior`` (and so needs it in the shards)."""

    build: Callable[[TrainConfig], torch.nn.Module]
    loss: Callable
    predictor: Callable
    uses_prior: bool


def training_terms(net, batch: PairBatch, cfg: TrainConfig, generator=None) -> LossTerms:
    """The loss of DiFF and temporal DiFF, one for both: ``flow_matching_terms`` of their
    training pass (``net(batch, cfg, generator)``; ``net`` the model or its DDP wrapper)."""
    return flow_matching_terms(net(batch, cfg, generator), batch.flow_valid, cfg.seg_weight, cfg.track_weight)


def training_loss(net, batch: PairBatch, cfg: TrainConfig, generator=None) -> torch.Tensor:
    """The total of ``training_terms``."""
    return training_terms(net, batch, cfg, generator).total


METHODS: dict[str, Method] = {
    "diff": Method(
        build=lambda cfg: DiFF(cfg.model),
        loss=training_terms,
        predictor=lambda model, cfg, prior, steps, device, fps_hz: DiFFPredictor(model, cfg, prior, steps, device),
        uses_prior=True,
    ),
    "flot": Method(
        build=lambda cfg: FLOT(),
        loss=lambda net, batch, cfg, generator=None: LossTerms(flot_loss(net, batch)),
        predictor=lambda model, cfg, prior, steps, device, fps_hz: FLOTPredictor(model, device),
        uses_prior=False,
    ),
    "diff-t": Method(
        build=lambda cfg: TemporalDiFF(cfg.model),
        loss=training_terms,
        predictor=lambda model, cfg, prior, steps, device, fps_hz: TemporalPredictor(
            model, cfg, prior, steps, device, fps_hz
        ),
        uses_prior=True,
    ),
}
assert tuple(METHODS) == METHOD_NAMES, "config.METHOD_NAMES and methods.METHODS must list the same methods"


def build_model(cfg: TrainConfig) -> torch.nn.Module:
    """The untrained model of ``cfg.method``, with the parameters its loss never reaches
    frozen (``freeze_unreached``)."""
    model = METHODS[cfg.method].build(cfg)
    freeze_unreached(model, cfg)
    return model


def freeze_unreached(model: torch.nn.Module, cfg: TrainConfig) -> None:
    """``requires_grad = False`` on the parameters no gradient reaches under ``cfg``: a
    DiFF-T segmentation head with ``seg_weight = 0`` (the track reads its labels detached).
    DDP expects a gradient for every trainable parameter and stops at the second step
    otherwise; AdamW skips parameters without one, so a single process trains the same."""
    if cfg.method == "diff-t" and getattr(model, "segment", None) is not None and cfg.seg_weight == 0:
        model.segment.requires_grad_(False)


def model_loss(net, batch: PairBatch, cfg: TrainConfig, generator=None) -> torch.Tensor:
    """The training loss of ``cfg.method`` on a batch."""
    return model_loss_terms(net, batch, cfg, generator).total


def model_loss_terms(net, batch: PairBatch, cfg: TrainConfig, generator=None) -> LossTerms:
    """The training loss of ``cfg.method`` on a batch, with its parts."""
    return METHODS[cfg.method].loss(net, batch, cfg, generator)


def predictor_for(
    model,
    cfg: TrainConfig,
    prior: str | None = None,
    steps: int | None = None,
    device="cpu",
    samples: int = 1,
    spread_scale: float = 1.0,
    fps_hz: float = FRAME_RATE_HZ,
):
    """The predictor of a trained model (``predict(sample) -> (N, 3)`` metres). ``samples``
    K > 1: DiFF's mean of K flows from K noisy starts, with their spread (times
    ``spread_scale``, a calibration fitted on validation subjects) in the evaluation.
    ``fps_hz``: the data's frame rate (``data_frame_rate``), for a centred window's name."""
    if samples > 1:
        if cfg.method != "diff":
            raise UserError(
                f"--samples {samples}: only DiFF (method diff) samples several starts; this checkpoint "
                f"is method {cfg.method!r}"
            )
        return DiFFPredictor(model, cfg, prior, steps, device, samples=samples, spread_scale=spread_scale)
    return METHODS[cfg.method].predictor(model, cfg, prior, steps, device, fps_hz)
