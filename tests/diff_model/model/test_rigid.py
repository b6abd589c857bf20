"""The rigid part motion (``diff_model.model.rigid``): twists recovered exactly from
noise-free radial displacements, the track as its infinite-ridge limit, and parts too
small for a rotation left to the track."""

import torch

from diff_model.model.rigid import MIN_ROTATION_MASS, TwistPrior, part_twists, radial_rows, rigid_flow, twist_start
from diff_model.model.track import part_centroids, track_start

#: Priors that leave the fit to the data: the exact twist is the least-squares solution.
NEARLY_FREE = TwistPrior(translation_weight=1e-9, rotation_ridge_m2=1e-12)


def spread_part(n: int = 60, centre=(0.4, 0.3, 0.9), seed: int = 0) -> torch.Tensor:
    """(1, n, 3) points of one part close to the radar, so that their lines of sight
    differ by tens of degrees and every component of the twist moves some radial share."""
    g = torch.Generator().manual_seed(seed)
    return (torch.tensor(centre, dtype=torch.float64) + 0.3 * torch.randn(n, 3, generator=g, dtype=torch.float64))[None]


def radial_of(flow: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
    return (flow * xyz / xyz.norm(dim=-1, keepdim=True)).sum(-1)


def across_line_of_sight(omega: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """``omega`` (1, P, 3) without its share along the line through the radar and each
    centroid c (1, P, 3): the rotation one frame's Doppler cannot see, which the ridge keeps 0."""
    axis = c / c.norm(dim=-1, keepdim=True)
    return omega - (omega * axis).sum(-1, keepdim=True) * axis


#: Priors for a track that gives v exactly: the fit leaves v where it is and finds omega from the Doppler.
TRACK_KNOWN = TwistPrior(translation_weight=1e3, rotation_ridge_m2=1e-9)


def assert_twist_recovered(xyz, w, c, v, raw) -> torch.Tensor:
    """The twists (v, raw without its share along each line of sight) fitted from their own
    noise-free radial displacements with v as the track: recovered exactly; their flow."""
    omega = across_line_of_sight(raw, c)
    truth = rigid_flow(xyz, w, c, v, omega)
    fit_v, fit_omega = part_twists(xyz, radial_of(truth, xyz), w, c, v, TRACK_KNOWN)
    torch.testing.assert_close(fit_v, v, atol=1e-9, rtol=0)
    torch.testing.assert_close(fit_omega, omega, atol=1e-6, rtol=0)
    return truth


def one_part(xyz):
    w = torch.ones(*xyz.shape[:2], 1, dtype=xyz.dtype)
    c, _ = part_centroids(xyz[:, None], w[:, None], torch.ones(1, 1, dtype=torch.bool))
    return w, c[:, 0]


def test_the_radial_displacements_pin_the_motion_continued_to_the_radar():
    xyz = spread_part()
    w, c = one_part(xyz)
    v = torch.tensor([[[0.004, -0.002, 0.003]]], dtype=torch.float64)
    omega = torch.tensor([[[0.03, -0.05, 0.02]]], dtype=torch.float64)
    radial = radial_of(rigid_flow(xyz, w, c, v, omega), xyz)
    fit_v, fit_omega = part_twists(xyz, radial, w, c, torch.zeros_like(v), NEARLY_FREE)
    at_origin = v - torch.linalg.cross(omega, c, dim=-1)
    torch.testing.assert_close(fit_v - torch.linalg.cross(fit_omega, c, dim=-1), at_origin, atol=1e-9, rtol=0)
    torch.testing.assert_close(radial_of(rigid_flow(xyz, w, c, fit_v, fit_omega), xyz), radial, atol=1e-10, rtol=0)


def test_a_known_twist_is_recovered_from_noise_free_radial_displacements_and_its_track():
    """The track gives v; the Doppler the rotation across the line through the radar and
    the centroid (about that line it moves no return radially, and the ridge keeps it 0)."""
    xyz = spread_part(seed=1)
    w, c = one_part(xyz)
    v = torch.tensor([[[-0.006, 0.001, 0.002]]], dtype=torch.float64)
    raw = torch.tensor([[[-0.02, 0.04, 0.06]]], dtype=torch.float64)
    truth = assert_twist_recovered(xyz, w, c, v, raw)
    measured = radial_of(truth, xyz).unsqueeze(-1) * xyz / xyz.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(twist_start(measured, xyz, w, c, v, 1.0, TRACK_KNOWN), truth, atol=1e-8, rtol=0)


def test_each_part_is_fitted_to_its_own_returns():
    a, b = spread_part(40, (0.3, 0.2, 1.0), 2), spread_part(40, (-0.5, 0.1, 1.2), 3)
    xyz = torch.cat([a, b], dim=1)
    w = torch.zeros(1, 80, 2, dtype=torch.float64)
    w[0, :40, 0] = w[0, 40:, 1] = 1.0
    c, _ = part_centroids(xyz[:, None], w[:, None], torch.ones(1, 1, dtype=torch.bool))
    c = c[:, 0]
    v = torch.tensor([[[0.004, 0.0, 0.001], [-0.003, 0.002, 0.0]]], dtype=torch.float64)
    raw = torch.tensor([[[0.05, 0.0, -0.02], [0.0, -0.03, 0.04]]], dtype=torch.float64)
    assert_twist_recovered(xyz, w, c, v, raw)


def test_rigid_flow_blends_the_soft_parts_motions():
    xyz = torch.tensor([[[1.0, 0.0, 2.0], [0.0, 1.0, 2.0]]], dtype=torch.float64)
    c = torch.tensor([[[0.0, 0.0, 2.0], [1.0, 1.0, 2.0]]], dtype=torch.float64)
    v = torch.tensor([[[0.01, 0.0, 0.0], [0.0, 0.0, 0.02]]], dtype=torch.float64)
    omega = torch.tensor([[[0.0, 0.0, 0.1], [0.0, 0.0, 0.0]]], dtype=torch.float64)
    w = torch.tensor([[[1.0, 0.0], [0.25, 0.75]]], dtype=torch.float64)
    out = rigid_flow(xyz, w, c, v, omega)
    # part 0 turns by 0.1 rad about z through its centre: (1, 0) moves to +y, (0, 1) to -x
    torch.testing.assert_close(out[0, 0], torch.tensor([0.01, 0.1, 0.0], dtype=torch.float64))
    expected = 0.25 * torch.tensor([0.01 - 0.1, 0.0, 0.0]) + 0.75 * torch.tensor([0.0, 0.0, 0.02])
    torch.testing.assert_close(out[0, 1], expected.double())


def test_radial_rows_map_a_twist_to_the_radial_share_of_its_motion():
    xyz = spread_part(10, seed=4)
    w, c = one_part(xyz)
    theta = torch.tensor([0.01, -0.02, 0.005, 0.3, -0.1, 0.2], dtype=torch.float64)
    flow = rigid_flow(xyz, w, c, theta[:3].view(1, 1, 3), theta[3:].view(1, 1, 3))
    torch.testing.assert_close(radial_rows(xyz, c)[:, :, 0] @ theta, radial_of(flow, xyz))


def test_an_infinite_ridge_gives_back_the_part_track():
    xyz = spread_part(30, (0.2, 0.1, 3.0), 5)
    w = torch.softmax(torch.randn(1, 30, 3, generator=torch.Generator().manual_seed(6), dtype=torch.float64), -1)
    c, _ = part_centroids(xyz[:, None], w[:, None], torch.ones(1, 1, dtype=torch.bool))
    u = torch.randn(1, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(7)) * 0.01
    prior_flow = 0.003 * xyz / xyz.norm(dim=-1, keepdim=True)
    stiff = TwistPrior(translation_weight=1e12, rotation_ridge_m2=1e12)
    torch.testing.assert_close(
        twist_start(prior_flow, xyz, w, c[:, 0], u, 1.0, stiff), track_start(prior_flow, xyz, w, u, 1.0)
    )


def test_a_part_too_small_for_a_rotation_keeps_the_track_and_an_empty_one_stays_finite():
    xyz = spread_part(12, seed=8)
    w = torch.zeros(1, 12, 3, dtype=torch.float64)
    w[0, :9, 0] = 1.0
    w[0, 9:, 1] = 1.0  # 3 returns: fewer than a rotation needs; part 2 has none
    assert 3 < MIN_ROTATION_MASS <= 9
    c, _ = part_centroids(xyz[:, None], w[:, None], torch.ones(1, 1, dtype=torch.bool))
    u = torch.full((1, 3, 3), 0.002, dtype=torch.float64)
    radial = torch.randn(1, 12, dtype=torch.float64, generator=torch.Generator().manual_seed(9)) * 0.01
    v, omega = part_twists(xyz, radial, w, c[:, 0], u, TwistPrior())
    assert torch.isfinite(v).all() and torch.isfinite(omega).all()
    torch.testing.assert_close(v[0, 1:], u[0, 1:])
    assert (omega[0, 1:] == 0).all() and omega[0, 0].abs().sum() > 0
