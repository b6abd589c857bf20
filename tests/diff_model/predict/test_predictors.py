"""diff_model.predict: every method, trained or not, meets the one ``Predictor`` contract and
predicts a finite (N, 3) flow for frame K's points through it."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from diff_model.config import CONFIGS
from diff_model.data.pairs import open_split
from diff_model.model.rigid import TwistPrior
from diff_model.predict.baselines import DopplerPrior, NearestTarget, PartTrack, ZeroFlow
from diff_model.predict.methods import build_model, predictor_for
from diff_model.predict.predictors import Predictor

TRAINABLE = {
    "diff": CONFIGS["tiny"],
    "flot": replace(CONFIGS["tiny"], method="flot"),
    "diff-t": CONFIGS["tiny-t-causal"],
}


def _predict(pred: Predictor, shard_dir) -> np.ndarray:
    sample = open_split(shard_dir, "test", window_offsets=getattr(pred, "window_offsets", ()))[0]
    flow = pred.predict(sample)
    assert flow.shape == (len(sample["pc1"]), 3) and np.isfinite(flow).all(), (pred.name, flow.shape)
    return flow


@pytest.mark.parametrize("method", sorted(TRAINABLE))
def test_every_trainable_method_predicts_through_the_one_contract(shard_dir, method):
    torch.manual_seed(0)
    cfg = TRAINABLE[method]
    pred = predictor_for(build_model(cfg), cfg, "doppler")
    assert isinstance(pred, Predictor) and pred.name
    _predict(pred, shard_dir)


def test_every_baseline_predicts_through_the_one_contract(shard_dir):
    offsets = CONFIGS["tiny-t-causal"].model.window_offsets
    rigid = PartTrack(offsets, parts=20, twist=TwistPrior())
    for pred in (ZeroFlow(), DopplerPrior(), NearestTarget(), PartTrack(offsets, parts=20), rigid):
        assert isinstance(pred, Predictor) and pred.name
        flow = _predict(pred, shard_dir)
        if isinstance(pred, ZeroFlow):
            assert not flow.any()


def test_the_contract_refuses_what_does_not_meet_it():
    class NoName:
        def predict(self, sample):
            return np.zeros((0, 3))

    assert not isinstance(NoName(), Predictor)


def test_a_centred_window_states_its_latency_at_the_data_frame_rate(shard_dir):
    """3 future frames are 100 ms at the Arbe radar's 30 frames/s and 300 ms at milliFlow's 10."""
    from diff_model.config import latency_frames
    from diff_model.data.pairs import data_frame_rate

    cfg = CONFIGS["tiny-t-centred"]
    lag = latency_frames(cfg.model)
    model = build_model(cfg)
    assert data_frame_rate(shard_dir) == 30.0
    for fps, ms in ((30.0, lag * 1000 / 30), (10.0, lag * 100)):
        assert f"uses {lag} future frames, {ms:.0f} ms" in predictor_for(model, cfg, "doppler", fps_hz=fps).name
        assert f"{ms:.0f} ms" in PartTrack(cfg.model.window_offsets, parts=20, fps_hz=fps).name
