"""The flow-matching path, its loss and start state, and FLOT's transport."""

from dataclasses import replace

import pytest
import torch

from diff_model.config import CONFIGS
from diff_model.data.batch import PairBatch
from diff_model.flow_matching import PathSample, StartSpec, euler, flow_matching_loss, rectified_path, start_state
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
    oracle = lambda batch, st, t, cond: (batch.flow - st) / (1 - t)[:, None, None]  # noqa: E731
    assert float(flow_matching_loss(oracle, b, spec, True, torch.Generator().manual_seed(3))) < 1e-10
    zero = lambda batch, st, t, cond: torch.zeros_like(st)  # noqa: E731
    loss = float(flow_matching_loss(zero, b, spec, True, torch.Generator().manual_seed(3)))
    s0 = start_state(spec, b.prior_doppler, b.prior_radial, torch.Generator().manual_seed(3), xyz=b.pc1)
    ok = b.flow_valid
    expect = float(((b.flow - s0) ** 2).sum(-1)[ok].mean() / 3)  # invalid points do not count
    assert loss == pytest.approx(expect, rel=1e-5)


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
