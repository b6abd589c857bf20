"""diff_model.model.network: DiFF on clouds of any size, its switches, equal results on every
kernel, and its sampler ``sample_flow``."""

from dataclasses import replace

import pytest
import torch

from diff_model.config import CONFIGS
from diff_model.data.batch import PairBatch, collate_pairs
from diff_model.data.pairs import FixedSizePairs, open_split
from diff_model.flow_matching import StartSpec, flow_matching_loss, rectified_path, start_state
from diff_model.model import kan
from diff_model.model.network import DiFF, normalise_features, sample_flow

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
            s = s + model(PairBatch(p1, p2, f1, f2), s, t, torch.zeros(1, n, 3)) / 3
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
        flow_matching_loss(net, batch, StartSpec.of(cfg), conditioning == "dynamic", torch.Generator().manual_seed(1))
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
        v = net(PairBatch(p1, p2, f, f), s, t)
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
    assert (s - s0).abs().max() > 1e-3  # the field is not trivially zero
    assert torch.allclose(fast, s, atol=1e-6)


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
