"""The model's switches at tiny size: backward warp, input geometry under the
radar-symmetry augmentation, the noisy radial prior, decoder widths, per-epoch validation,
the ideal radar, the encoder's centring and two-frame run batches."""

import dataclasses
import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from diff_model.cli import main as dm
from diff_model.config import CONFIGS, ConfigError, RunOptions, from_dict
from diff_model.data.batch import PairBatch, collate_pairs
from diff_model.data.pairs import FixedSizePairs, open_split, pair_runs, random_radar_symmetry
from diff_model.flow_matching import StartSpec, flow_matching_loss, noisy_radial_prior
from diff_model.model.encoder import geometry_input
from diff_model.model.network import DiFF, backward_warp, model_features, sample_flow
from diff_model.training.loop import train
from mmflow_data.mmbody import MmBodyRoot
from mmflow_data.synth import RadarConfig, SynthConfig, synthesize
from mmflow_data.synth.radar import VELOCITY_STEP_MPS
from tests.conftest import count_encoder_rows, losses_and_gradients

TINY = CONFIGS["tiny"]


def test_backward_warp_against_brute_force():
    g = torch.Generator().manual_seed(0)
    xyz1, xyz2 = torch.rand(2, 30, 3, generator=g), torch.rand(2, 25, 3, generator=g)
    flow = 0.05 * torch.randn(2, 30, 3, generator=g)
    got = backward_warp(xyz1, flow, xyz2)
    warped = (xyz1 + flow).numpy()
    for b in range(2):
        for j, q in enumerate(xyz2[b].numpy()):
            d = np.linalg.norm(warped[b] - q, axis=1)
            near = np.argsort(d)[:3]
            w = 1 / d[near]
            want = q - (w[:, None] * flow[b].numpy()[near]).sum(0) / w.sum()
            assert np.allclose(got[b, j].numpy(), want, atol=1e-5)


def test_backward_warp_model_runs_and_differs_from_forward():
    torch.manual_seed(0)
    fwd = DiFF(TINY.model)
    bwd = DiFF(replace(TINY.model, warp="backward"))
    bwd.load_state_dict(fwd.state_dict())
    p1 = torch.rand(1, 40, 3) + torch.tensor([0.0, 3.0, 0.0])
    p2, f, flow = p1 + 0.01, torch.randn(1, 40, 2), 0.02 * torch.randn(1, 40, 3)
    enc = fwd.encode(p1, p2, f, f)
    assert not torch.allclose(fwd.condition(enc, flow), bwd.condition(enc, flow))


@pytest.mark.parametrize("geometry", ["absolute", "centred_rhat"])
def test_geometry_inputs_commute_with_the_radar_symmetry(geometry):

    rng = np.random.default_rng(0)
    xyz = torch.tensor(rng.normal(size=(1, 20, 3)) * 0.3 + [0, 3.5, 0])
    for _ in range(5):
        R = torch.tensor(random_radar_symmetry(rng))
        moved = xyz @ R.T
        a = geometry_input(moved, moved - moved.mean(1, keepdim=True), geometry)
        b = geometry_input(xyz, xyz - xyz.mean(1, keepdim=True), geometry)
        # every 3-column block of the input turns with the points (r_hat included)
        assert torch.allclose(a, torch.cat([blk @ R.T for blk in b.split(3, dim=-1)], dim=-1), atol=1e-9)


def test_augmented_samples_keep_the_prior_on_the_line_of_sight(shard_dir):

    data = FixedSizePairs(open_split(shard_dir, "train"), 64, 0, augment=True)
    for i in range(4):
        s = data[i]
        r = s["pc1"] / s["pc1"].norm(dim=-1, keepdim=True)
        for key in ("prior_doppler", "prior_radial"):
            cross = torch.linalg.cross(s[key], r)
            assert cross.norm(dim=-1).max() < 1e-5  # still radial after the turn and mirror


def test_noisy_radial_prior_is_quantised_to_the_bin():
    g = torch.Generator().manual_seed(0)
    xyz = torch.randn(3, 50, 3, generator=g) + torch.tensor([0.0, 3.0, 0.0])
    r = xyz / xyz.norm(dim=-1, keepdim=True)
    radial = (0.02 * torch.randn(3, 50, 1, generator=g)) * r
    cfg = replace(TINY, noisy_prior_flip_prob=0.0, noisy_prior_scale_std=0.0)
    out = noisy_radial_prior(radial, xyz, StartSpec.of(cfg), g)
    v = (out * r).sum(-1) / cfg.noisy_prior_bin_m
    assert torch.allclose(v, v.round(), atol=1e-4)
    assert torch.linalg.cross(out, r).norm(dim=-1).max() < 1e-6
    flipped = noisy_radial_prior(radial, xyz, StartSpec.of(replace(cfg, noisy_prior_flip_prob=1.0)), g)
    assert torch.allclose(flipped, -out, atol=1e-7)
    jitter = noisy_radial_prior(radial, xyz, StartSpec.of(replace(cfg, noisy_prior_scale_std=0.1)), g)
    ratio = (jitter * r).sum(-1) / (out * r).sum(-1).where(out.norm(dim=-1) > 0, torch.tensor(1.0))
    per_sample = [torch.unique(ratio[b][out[b].norm(dim=-1) > 0].round(decimals=5)).numel() for b in range(3)]
    assert per_sample == [1, 1, 1]  # one scale per sample


def test_deeper_decoder_sampler_equals_the_forward_pass():
    cfg = replace(TINY.model, decoder_widths=(24, 16, 8))
    torch.manual_seed(0)
    model = DiFF(cfg).eval()
    torch.nn.init.normal_(model.decoder.head.weight, std=0.3)
    assert [layer.linear.out_features for layer in model.decoder.layers] == [24, 16, 8]
    p1 = torch.rand(1, 30, 3) + torch.tensor([0.0, 3.0, 0.0])
    f = torch.randn(1, 30, 2)

    with torch.no_grad():
        pair = PairBatch(p1, p1 + 0.01, f, f)
        out = sample_flow(model, pair, torch.zeros(1, 30, 3), steps=2)
        s = torch.zeros(1, 30, 3)
        for i in range(2):
            s = s + model(pair, s, torch.full((1,), i / 2), torch.zeros(1, 30, 3)) / 2
    assert torch.allclose(out, s, atol=1e-5)
    assert from_dict({"name": "tiny", "model": {"decoder_widths": [24, 16, 8]}}).model.decoder_widths == (24, 16, 8)


@pytest.mark.slow
def test_validation_metrics_land_in_the_log(val_shards, tmp_path):

    cfg = replace(TINY, epochs=2, max_train_samples=4, val_split="val", val_max_samples=3)
    train(val_shards, cfg, tmp_path / "run", RunOptions(progress=False))
    log = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert len(log) == 2
    for e in log:
        assert e["val_samples"] == 3 and e["val_epe3d_mm"] > 0 and e["val_doppler_epe3d_mm"] > 0
        assert e["val_point_p99_mm"] >= e["val_point_p95_mm"]


@pytest.mark.slow
def test_ideal_radar_emits_exact_hits(tmp_path):

    root = tmp_path / "ideal"
    synthesize(
        root,
        SynthConfig(train_sequences=1, test_scenes=(), frames=2, seed=1, radar=RadarConfig(ideal=True)),
        progress=False,
    )
    seq = MmBodyRoot(root).sequences[0]
    v = seq.radar(0).velocity
    truth = np.load(seq.truth_path(0))
    assert not truth["is_ghost"].any() and truth["is_body"].sum() > 500
    moving = np.abs(v) > 1e-3
    off_grid = np.abs(v[moving] / VELOCITY_STEP_MPS - np.round(v[moving] / VELOCITY_STEP_MPS)) > 0.01
    assert off_grid.mean() > 0.5  # exact velocities, not bins


def test_frame_centring_centres_each_cloud_on_its_own_mean():
    """'frame' centring moves PC2's encoding to its own mean; 'source' (the paper's) keeps
    PC1's for both, and PC1's encoding is the same under either."""
    torch.manual_seed(0)
    source = DiFF(TINY.model)
    frame = DiFF(replace(TINY.model, centring="frame"))
    frame.load_state_dict(source.state_dict())
    g = torch.Generator().manual_seed(1)
    xyz1 = torch.randn(2, 20, 3, generator=g)
    xyz2 = xyz1 + torch.tensor([0.3, 0.0, 0.0])  # the whole frame moved: its own-centred input is frame K's
    feat = torch.randn(2, 20, 2, generator=g)
    a, b = source.encode(xyz1, xyz2, feat, feat), frame.encode(xyz1, xyz2, feat, feat)
    assert torch.allclose(a.f1, b.f1, atol=1e-6)
    assert torch.allclose(b.f2, b.f1, atol=1e-5) and not torch.allclose(a.f2, a.f1, atol=1e-3)


def test_a_two_frame_run_batch_encodes_each_frame_once_with_the_naive_result(shard_dir, monkeypatch):
    """In a run, frame K + 1 of one pair is frame K of the next, drawn as the same points
    and turned the same way; under 'frame' centring DiFF encodes the run's B + 1 frames
    once, and the loss and its gradients equal those of encoding every pair's two frames."""
    split = open_split(shard_dir, "train")
    runs = pair_runs(split.samples, 4)
    data = FixedSizePairs(split, 32, seed=2, augment=True, runs=runs)
    members = np.flatnonzero(runs == runs[0])
    batch = collate_pairs([data[int(i)] for i in members])
    assert len(members) == 4 and torch.equal(batch.pair_key[1:], batch.pair_key[:-1] + 1)
    assert all(torch.equal(batch.pc2[i], batch.pc1[i + 1]) for i in range(3))
    assert all(torch.equal(batch.feat2[i], batch.feat1[i + 1]) for i in range(3))
    cfg = from_dict({"name": "tiny", "run_batches": True, "model": {"centring": "frame"}})
    torch.manual_seed(0)
    model = DiFF(cfg.model)
    frames = count_encoder_rows(monkeypatch, model)
    losses, grads = losses_and_gradients(
        model,
        lambda b: flow_matching_loss(model, b, StartSpec.of(cfg), True, torch.Generator().manual_seed(3)),
        (batch, dataclasses.replace(batch, pair_key=None)),
    )
    assert frames == [5, 8]  # the run's 5 frames once, against the pairs' 2 x 4
    assert torch.allclose(losses[0], losses[1], rtol=1e-6, atol=0)
    assert all(torch.allclose(a, b, rtol=1e-5, atol=1e-10) for a, b in zip(*grads))


def test_source_centred_run_batches_centre_each_run_on_its_mean(shard_dir, monkeypatch):
    """Under 'source' centring a run batch encodes each frame once too, all frames of a
    run on the run's one centre (the mean of its frames' means): the same loss as encoding
    every pair's two frames on that centre instead of its PC1 mean."""
    split = open_split(shard_dir, "train")
    runs = pair_runs(split.samples, 3)
    data = FixedSizePairs(split, 32, seed=1, augment=True, runs=runs)
    members = [int(i) for r in np.unique(runs)[:2] for i in np.flatnonzero(runs == r)]
    batch = collate_pairs([data[i] for i in members])  # two runs in one batch
    cfg = from_dict({"name": "tiny", "run_batches": True})
    torch.manual_seed(0)
    model = DiFF(cfg.model)
    centres = {}
    for run in np.unique(runs[members]):
        b_run = [j for j, i in enumerate(members) if runs[i] == run]
        frames = torch.cat([batch.pc1[b_run], batch.pc2[b_run[-1:]]])
        centres[run] = frames.mean(dim=1).mean(dim=0)
    centre = torch.stack([centres[runs[i]] for i in members])[:, None]
    encoder = model.encoder.forward
    shared = model.encode_pair(batch)
    f1, f2 = (model_features(f, cfg.model) for f in (batch.feat1, batch.feat2))
    assert torch.allclose(shared.f1, encoder(batch.pc1, f1, centre), atol=1e-5)
    assert torch.allclose(shared.f2, encoder(batch.pc2, f2, centre), atol=1e-5)
    frames = count_encoder_rows(monkeypatch, model)
    model.encode_pair(batch)
    assert frames == [len(members) + 2]  # each run's pairs plus its last frame K + 1


def test_run_batches_are_refused_on_flot_and_centring_is_a_choice():
    with pytest.raises(ConfigError, match="method 'flot' has no frame encoding"):
        from_dict({"name": "tiny", "method": "flot", "run_batches": True})
    with pytest.raises(ConfigError, match="model.centring"):
        from_dict({"name": "tiny", "model": {"centring": "pair"}})


@pytest.mark.slow
def test_the_command_line_trains_two_frame_diff_on_run_batches(shard_dir, tmp_path, monkeypatch):
    """--run-batches reaches the trainer: every batch is one run, its frames encoded once."""
    frames = []
    encode_run = DiFF.encode_run
    monkeypatch.setattr(DiFF, "encode_run", lambda self, *a: frames.append(a[0].shape[0]) or encode_run(self, *a))
    out = tmp_path / "run"
    args = ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(out), "--epochs", "1"]
    r = CliRunner().invoke(dm, args + ["--run-batches"])
    assert r.exit_code == 0, r.output
    assert frames and all(0 < n <= TINY.batch_size for n in frames)
    saved = torch.load(out / "checkpoint.pt", weights_only=True)
    assert saved["config"]["run_batches"] is True
