"""diff_model.model.network: DiFF on clouds of any size, its switches, equal results on every
kernel, and its sampler ``sample_flow``."""

import dataclasses
from dataclasses import replace

import numpy as np
import pytest
import torch

from diff_model.config import CONFIGS, from_dict
from diff_model.data.batch import PairBatch, collate_pairs
from diff_model.data.pairs import FixedSizePairs, open_split, pair_runs
from diff_model.flow_matching import StartSpec, rectified_path, start_state
from diff_model.model import kan
from diff_model.model.network import DiFF, backward_warp, model_features, normalise_features, sample_flow
from tests.conftest import assert_same_training_step, count_encoder_rows

TINY = CONFIGS["tiny"]


def _lively(net: DiFF, head_std: float) -> DiFF:
    """``net`` with its rationals away from SiLU (w = 0.5) and a non-zero head, so that
    every kernel's part of the output shows."""
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, kan.Rational):
                m.w.fill_(0.5)
        net.decoder.head.weight.normal_(0, head_std)
    return net


@pytest.mark.parametrize("n,m", [(37, 53), (5, 3), (200, 64)])
def test_variable_sizes_at_inference(n, m):
    torch.manual_seed(0)
    model = DiFF(TINY.model).eval()
    torch.nn.init.normal_(model.decoder.head.weight, std=0.5)  # an untrained head is zero: s0 would come back
    p1, p2 = torch.randn(1, n, 3), torch.randn(1, m, 3)
    f1, f2 = torch.randn(1, n, 2), torch.randn(1, m, 2)
    out = sample_flow(model, PairBatch(p1, p2, f1, f2), torch.zeros(1, n, 3), steps=3)
    assert out.shape == (1, n, 3) and torch.isfinite(out).all()
    assert out.abs().max() > 1e-4  # the field moved the state
    # the sampler is the Euler integration of the full forward pass over the same clouds
    s = torch.zeros(1, n, 3)
    with torch.no_grad():
        for i in range(3):
            t = torch.full((1,), i / 3)
            s = s + model.velocity_at(PairBatch(p1, p2, f1, f2), s, t, torch.zeros(1, n, 3)) / 3
    # the sampler conditions on c_0 from S_0 (zeros here), as the forward pass above does
    assert torch.allclose(out, s, atol=1e-5)


def test_static_and_mlp_variants_differ_where_they_should(shard_dir):
    """MLP layers hold no rational activation; static conditioning computes the cost
    volume from S_0, so its loss does not depend on where S_t is on the path, while the
    dynamic one's does."""

    assert not any(isinstance(x, kan.Rational) for x in DiFF(replace(TINY.model, activation="mlp")).modules())
    assert any(isinstance(x, kan.Rational) for x in DiFF(TINY.model).modules())
    data = FixedSizePairs(open_split(shard_dir, "train"), 64, 0)
    batch = collate_pairs([data[i] for i in range(2)])
    calls = []
    for conditioning in ("static", "dynamic"):
        cfg = replace(TINY, model=replace(TINY.model, conditioning=conditioning))
        torch.manual_seed(0)
        net = DiFF(cfg.model)
        seen = []
        net.cost.register_forward_hook(lambda mod, args, out: seen.append(args[4].clone()))
        net(batch, cfg, torch.Generator().manual_seed(1))  # one training pass
        calls.append(seen[0])
    # the loss's own draws, repeated: S_0 from the start spec, then t per pair; S_t on the rectified path
    g = torch.Generator().manual_seed(1)
    s0 = start_state(StartSpec.of(cfg), batch.prior_doppler, batch.prior_radial, g, xyz=batch.pc1)
    t = torch.rand(batch.size, generator=g)
    s_t = rectified_path(s0, batch.flow, t).s_t
    assert torch.allclose(calls[0], s0, atol=1e-7)  # static: the cost volume saw S_0 itself
    assert torch.allclose(calls[1], s_t, atol=1e-7)  # dynamic: S_t
    assert (calls[1] - calls[0]).abs().max() > 1e-4


def test_diff_forward_and_grads_equal_across_kernels(monkeypatch):
    """The whole network, fused C++ kernels against the eager reference."""
    torch.manual_seed(0)
    net = _lively(DiFF(replace(TINY.model, width=32, cost_width=32, rational_groups=8)), 0.1)
    p1 = torch.randn(2, 48, 3)
    p2 = p1 + 0.02 * torch.randn(2, 48, 3)
    f = torch.randn(2, 48, 2)
    s = 0.01 * torch.randn(2, 48, 3)
    t = torch.rand(2)
    out = {}
    for backend in ("eager", "cpp"):
        monkeypatch.setenv("MMFLOW_KERNELS", backend)
        v = net.velocity_at(PairBatch(p1, p2, f, f), s, t)
        out[backend] = (v, torch.autograd.grad(v.square().sum(), list(net.parameters())))
    assert torch.allclose(out["cpp"][0], out["eager"][0], rtol=1e-4, atol=1e-6)
    for p, r in zip(out["cpp"][1], out["eager"][1]):
        assert (p - r).abs().max() <= 1e-3 * max(1.0, r.abs().max().item())


def test_sample_flow_equals_the_plain_euler_loop():
    """The sampler's caches (encoder, c_0, the decoder's folded first layer, the time
    terms) change nothing: the plain loop v(S_t, t, c_0) gives the same flow."""
    torch.manual_seed(0)
    net = DiFF(TINY.model).eval()
    with torch.no_grad():
        net.decoder.head.weight.normal_(0, 0.3)
        net.decoder.head.bias.normal_(0, 0.1)
    p1 = torch.randn(2, 40, 3)
    p2 = p1 + 0.02 * torch.randn(2, 40, 3)
    f = torch.randn(2, 40, 2)
    s0 = 0.01 * torch.randn(2, 40, 3)
    steps = 4
    with torch.no_grad():
        fn = normalise_features(f, net.cfg)
        c0 = net.condition(net.encode(p1, p2, fn, fn), s0)
        s = s0
        for i in range(steps):
            s = s + net.velocity(c0, s, torch.full((2,), i / steps)) / steps
        fast = sample_flow(net, PairBatch(p1, p2, f, f), s0, steps)
        half, h = s0, 0.5 / steps  # stopped at t = 0.5: the same loop on the first half of the path
        for i in range(steps):
            half = half + net.velocity(c0, half, torch.full((2,), i * h)) * h
        stopped = sample_flow(net, PairBatch(p1, p2, f, f), s0, steps, end_time=0.5)
    assert (s - s0).abs().max() > 1e-3  # the field is not trivially zero
    assert torch.allclose(fast, s, atol=1e-6)
    assert torch.allclose(stopped, half, atol=1e-6) and not torch.allclose(stopped, s, atol=1e-4)


def test_sample_flow_equal_across_kernels(monkeypatch):
    """The Euler sampler with the C++ kernels (fused neighbour blocks and decoder rows)
    gives the eager reference's flow."""
    torch.manual_seed(0)
    net = _lively(DiFF(TINY.model).eval(), 0.3)
    p1 = torch.randn(2, 40, 3)
    p2 = p1 + 0.02 * torch.randn(2, 40, 3)
    f, s0 = torch.randn(2, 40, 2), 0.01 * torch.randn(2, 40, 3)
    flows = {}
    for backend in ("eager", "cpp"):
        monkeypatch.setenv("MMFLOW_KERNELS", backend)
        with torch.no_grad():
            flows[backend] = sample_flow(net, PairBatch(p1, p2, f, f), s0, 4)
    assert (flows["eager"] - s0).abs().max() > 1e-3  # the field is not trivially zero
    assert torch.allclose(flows["cpp"], flows["eager"], atol=1e-5)


def test_equal_size_clouds_encode_as_one_batch_exactly():
    """encode() stacks PC1 and PC2 when their shapes match; the features equal those of
    two separate encoder passes (and of the unequal-size path)."""
    torch.manual_seed(0)
    net = DiFF(TINY.model).eval()
    p1, p2 = torch.randn(2, 30, 3), torch.randn(2, 30, 3)
    f1, f2 = torch.randn(2, 30, 2), torch.randn(2, 30, 2)
    with torch.no_grad():
        enc = net.encode(p1, p2, f1, f2)
        centre = p1.mean(dim=1, keepdim=True)
        assert torch.allclose(enc.f1, net.encoder(p1, f1, centre), atol=1e-6)
        assert torch.allclose(enc.f2, net.encoder(p2, f2, centre), atol=1e-6)
        short = net.encode(p1, p2[:, :25], f1, f2[:, :25])
        assert torch.allclose(short.f1, enc.f1, atol=1e-6) and short.f2.shape == (2, 25, TINY.model.width)
        with pytest.raises(ValueError, match="use_features"):
            net.encode(p1, p2, None, None)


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


def test_the_two_warps_agree_under_a_uniform_flow_and_differ_under_a_varying_one():
    """Moving the source by a constant S or the target back by it gives every neighbour the
    same offset (target - S - source): the two cost volumes are equal. A flow that varies
    over the source moves the target by an interpolation of it, and they differ."""
    torch.manual_seed(0)
    fwd = DiFF(TINY.model)
    bwd = DiFF(replace(TINY.model, warp="backward"))
    bwd.load_state_dict(fwd.state_dict())
    p1 = torch.rand(1, 40, 3) + torch.tensor([0.0, 3.0, 0.0])
    p2, f = p1 + 0.01, torch.randn(1, 40, 2)
    enc = fwd.encode(p1, p2, f, f)
    uniform = torch.tensor([0.004, -0.003, 0.002]).expand(1, 40, 3)
    assert torch.allclose(fwd.condition(enc, uniform), bwd.condition(enc, uniform), atol=1e-5)
    varying = 0.02 * torch.randn(1, 40, 3)
    assert (fwd.condition(enc, varying) - bwd.condition(enc, varying)).abs().max() > 1e-3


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
            s = s + model.velocity_at(pair, s, torch.full((1,), i / 2), torch.zeros(1, 30, 3)) / 2
    assert torch.allclose(out, s, atol=1e-5)
    assert from_dict({"name": "tiny", "model": {"decoder_widths": [24, 16, 8]}}).model.decoder_widths == (24, 16, 8)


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
    assert_same_training_step(model, cfg, batch, dataclasses.replace(batch, pair_key=None))
    assert frames == [5, 8]  # the run's 5 frames once, against the pairs' 2 x 4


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
