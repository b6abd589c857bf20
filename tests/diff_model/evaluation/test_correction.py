"""The correction split: exact on constructed corrections, radial and tangential parts adding up."""

import numpy as np
import pytest

from diff_model.evaluation.correction import CORRECTION_SUMS, correction_summary, correction_sums


def _points(n=50, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)) + np.array([0.0, 4.0, 0.0])  # a body about 4 m out
    start = rng.normal(scale=0.01, size=(n, 3))
    flow = start + rng.normal(scale=0.003, size=(n, 3))
    return start, flow, xyz


@pytest.mark.parametrize("scale", [0.0, 0.3, 1.0, 1.7])
def test_a_correction_along_the_error_removes_its_own_share_and_fits_at_scale_one(scale):
    start, flow, xyz = _points()
    end = start + scale * (flow - start)
    s = correction_summary(correction_sums(start, end, flow, xyz))
    assert s["alpha"] == pytest.approx(scale) and s["size"] == pytest.approx(scale)
    assert s["alpha_radial"] == pytest.approx(scale) and s["alpha_tangential"] == pytest.approx(scale)
    assert s["best_scale"] == (None if scale == 0 else pytest.approx(1 / scale))
    assert s["points_improved"] == (1.0 if 0 < scale < 2 else 0.0)


def test_a_correction_across_the_error_removes_nothing_and_the_radial_share_is_the_line_of_sights():
    start, flow, xyz = _points()
    e = flow - start
    across = np.cross(e, np.array([0.3, -0.2, 0.9]))
    across -= (across * e).sum(1, keepdims=True) / (e * e).sum(1, keepdims=True) * e  # exactly perpendicular
    s = correction_summary(correction_sums(start, start + across, flow, xyz))
    assert s["alpha"] == pytest.approx(0.0, abs=1e-12) and s["best_scale"] == pytest.approx(0.0, abs=1e-12)
    assert s["size"] > 0 and s["points_improved"] == 0.0
    r = xyz / np.linalg.norm(xyz, axis=1, keepdims=True)
    radial = ((e * r).sum(1) ** 2).sum() / (e * e).sum()
    assert s["radial_share"] == pytest.approx(radial)
    # a purely radial correction of the radial error: alpha_radial 1, alpha_tangential 0
    e_r = (e * r).sum(1, keepdims=True) * r
    s = correction_summary(correction_sums(start, start + e_r, flow, xyz))
    assert s["alpha_radial"] == pytest.approx(1.0) and s["alpha_tangential"] == pytest.approx(0.0, abs=1e-12)
    assert s["alpha"] == pytest.approx(radial)


def test_sums_pool_over_pairs_and_an_empty_start_error_gives_none():
    start, flow, xyz = _points()
    end = start + 0.5 * (flow - start)
    halves = [correction_sums(start[a:b], end[a:b], flow[a:b], xyz[a:b]) for a, b in ((0, 20), (20, 50))]
    pooled = {k: halves[0][k] + halves[1][k] for k in CORRECTION_SUMS}
    whole = correction_sums(start, end, flow, xyz)
    assert pooled == pytest.approx(whole)
    none = correction_summary(correction_sums(flow, flow, flow, xyz))
    assert none["alpha"] is None and none["size"] is None and none["best_scale"] is None
    assert none["radial_share"] is None and none["points_improved"] == 0.0
