"""The flow-matching path, its loss and start state, and FLOT's transport."""

from dataclasses import replace

import pytest
import torch

from diff_model.config import CONFIGS
from diff_model.data.batch import PairBatch
from diff_model.flow_matching import (
    PathSample,
    StartSpec,
    TrainingPass,
    euler,
    flow_matching_loss,
    noisy_radial_prior,
    rectified_path,
    sample_path,
    start_state,
)
from diff_model.model.flot import FLOT

TINY = CONFIGS["tiny"]


def test_rectified_path_ends_and_velocity():
    g = torch.Generator().manual_seed(0)
    s0, gt = torch.randn(2, 5, 3, generator=g), torch.randn(2, 5, 3, generator=g)
    for tv in (0.0, 1.0, 0.3):
        path = rectified_path(s0, gt, torch.full((2,), tv))
        assert torch.allclose(path.s_t, s0 + tv * (gt - s0)) and torch.allclose(path.target, gt - s0)
        assert path.s0 is s0 and path.s_gt is gt and torch.all(path.t == tv)  # x_0, x_1 and t travel with it


def test_euler_takes_any_velocity_field():
    """The solver integrates a callable v(S, t): exact for a constant field, first order
    for dS/dt = t (S_1 = sum of i / steps^2 = (steps - 1) / (2 steps))."""
    s0 = torch.zeros(1, 4, 3)
    assert torch.allclose(euler(lambda s, t: torch.ones_like(s), s0, 5), torch.ones(1, 4, 3))
    assert torch.allclose(euler(lambda s, t: torch.full_like(s, t), s0, 4), torch.full((1, 4, 3), 3 / 8))
    assert torch.allclose(euler(lambda s, t: torch.ones_like(s), s0, 3, unit=0.01), torch.full((1, 4, 3), 0.01))
    # stopped at t = 0.5: half the constant field's way, and dS/dt = t sampled at 0, 0.125, 0.25, 0.375
    assert torch.allclose(euler(lambda s, t: torch.ones_like(s), s0, 5, end_time=0.5), torch.full((1, 4, 3), 0.5))
    assert torch.allclose(euler(lambda s, t: torch.full_like(s, t), s0, 4, end_time=0.5), torch.full((1, 4, 3), 3 / 32))
    assert isinstance(rectified_path(s0, s0 + 1, torch.zeros(1)), PathSample)


def _batch(n=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    b = {k: torch.randn(2, n, 3, generator=g) * 0.02 for k in ("pc1", "pc2", "flow", "prior_radial", "prior_doppler")}
    b["pc1"] = b["pc1"] + torch.tensor([0.0, 3.0, 0.0])
    b["pc2"] = b["pc2"] + torch.tensor([0.0, 3.0, 0.0])
    b["feat1"], b["feat2"] = torch.randn(2, n, 2, generator=g), torch.randn(2, n, 2, generator=g)
    b["flow_valid"] = torch.ones(2, n, dtype=torch.bool)
    b["flow_valid"][:, -4:] = False
    return PairBatch(**b)


def test_loss_is_zero_for_the_true_velocity_and_the_mse_otherwise():
    b = _batch()
    spec = StartSpec.of(TINY)
    g = torch.Generator().manual_seed(3)
    s0 = start_state(spec, b.prior_doppler, b.prior_radial, g, xyz=b.pc1)
    path = sample_path(s0, b.flow, g)
    assert torch.allclose(path.s_t, (1 - path.t)[:, None, None] * s0 + path.t[:, None, None] * b.flow)
    assert float(flow_matching_loss(TrainingPass(path.target, path.target), b.flow_valid)) == 0.0
    loss = float(flow_matching_loss(TrainingPass(torch.zeros_like(s0), path.target), b.flow_valid))
    expect = float(((b.flow - s0) ** 2).sum(-1)[b.flow_valid].mean() / 3)  # invalid points do not count
    assert loss == pytest.approx(expect, rel=1e-5)


def test_loss_adds_the_weighted_part_cross_entropy_where_the_pass_has_logits():
    v = torch.zeros(1, 2, 3)
    logits = torch.tensor([[[2.0, 0.0], [0.0, 1.0], [5.0, -5.0]]])
    labels = torch.tensor([[0, 0, -1]])  # the third point has no label
    ce = float(torch.nn.functional.cross_entropy(logits[0, :2], labels[0, :2]))
    out = TrainingPass(v, v, logits, labels)
    valid = torch.ones(1, 2, dtype=torch.bool)
    assert float(flow_matching_loss(out, valid, seg_weight=0.5)) == pytest.approx(0.5 * ce, rel=1e-6)
    assert float(flow_matching_loss(out, valid, seg_weight=0.0)) == 0.0
    assert float(flow_matching_loss(TrainingPass(v, v), valid, seg_weight=0.5)) == 0.0


def test_start_state_priors():
    b = _batch()
    cfg = replace(TINY, alpha=0.5, sigma=0.01, gaussian_std_m=2.0)
    exact = start_state(StartSpec.of(cfg, "doppler"), b.prior_doppler, b.prior_radial, noise=False)
    assert torch.equal(exact, 0.5 * b.prior_doppler)
    radial = start_state(StartSpec.of(cfg, "radial_gt"), b.prior_doppler, b.prior_radial, noise=False)
    assert torch.equal(radial, 0.5 * b.prior_radial)
    big = {k: torch.zeros(4, 4096, 3) for k in ("d", "r")}
    noisy = start_state(StartSpec.of(cfg, "doppler"), big["d"], big["r"], torch.Generator().manual_seed(0))
    assert float(noisy.std()) == pytest.approx(0.01, rel=0.05)
    gauss = start_state(StartSpec.of(cfg, "gaussian"), big["d"], big["r"], torch.Generator().manual_seed(0))
    assert float(gauss.std()) == pytest.approx(2.0, rel=0.05)


def test_flot_transport_matches_like_features_and_respects_the_support():
    torch.manual_seed(0)
    net = FLOT(sinkhorn_iters=50)
    with torch.no_grad():
        net.log_epsilon.fill_(-20.0)  # entropy at its floor
        net.log_gamma.fill_(10.0)  # mass penalty large: nearly balanced transport
    n = 12
    f = torch.nn.functional.normalize(torch.randn(1, n, 8), dim=-1)
    xyz1 = torch.rand(1, n, 3) * 0.3
    perm = torch.randperm(n)
    xyz2 = (xyz1 + 0.01)[:, perm]
    T = net.transport(f, f[:, perm], xyz1, xyz2)
    assert T.shape == (1, n, n) and torch.isfinite(T).all()
    # each source point sends its mass to the target with its own feature
    assert torch.equal(T[0].argmax(dim=1), torch.argsort(perm))
    assert torch.allclose(T.sum(dim=2), torch.full((1, n), 1.0 / n), rtol=0.05)
    # no mass to targets beyond the support radius
    far = xyz2 + torch.tensor([5.0, 0.0, 0.0])
    assert float(net.transport(f, f[:, perm], xyz1, far).abs().max()) == 0.0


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
