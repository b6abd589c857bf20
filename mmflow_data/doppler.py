"""Doppler geometry: radial directions, the radial and measured priors, and the fit that
recovers the Doppler sign and effective frame rate from data. The radar sits at the origin."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import UserError


def radial_directions(points: np.ndarray) -> np.ndarray:
    """Unit line-of-sight vectors r_i = p_i / |p_i|, (N, 3)."""
    return points / np.maximum(np.linalg.norm(points, axis=-1, keepdims=True), 1e-9)


def radial_prior(flow: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Radial projection of a flow, (s_i . r_i) r_i, (N, 3) m. Derived from the ground
    truth when ``flow`` is the ground truth: a training prior, not a test-time one."""
    r = radial_directions(points)
    return np.einsum("nc,nc->n", flow, r)[:, None] * r


def measured_prior(
    points: np.ndarray, velocity_mps: np.ndarray, fps: float = 30.0, scale: float = 1.0, sign: float = 1.0
) -> np.ndarray:
    """The measured Doppler prior alpha * sigma * v_i / C * r_i, (N, 3) m per frame."""
    return (scale * sign / fps) * np.asarray(velocity_mps)[:, None] * radial_directions(points)


#: Huber's tuning constant: 95 % efficiency against least squares for Gaussian residuals.
HUBER_K = 1.345
#: MAD times this estimates the standard deviation of Gaussian residuals (1 / Phi^-1(3/4)).
MAD_TO_SIGMA = 1.4826


#: A fit is trusted only with at least this many moving body points, ...
MIN_FIT_POINTS = 500
#: ... a correlation of measured velocity with ground-truth radial motion at least this
#: strong (quantised Doppler on a moving person gives 0.6-0.9 on synthetic data) ...
MIN_FIT_CORRELATION = 0.3
#: ... and an effective frame rate in this band (frames/s); otherwise it recommends nothing.
PLAUSIBLE_FPS = (1.0, 200.0)


@dataclass(frozen=True)
class DopplerFit:
    """Robust fit of measured velocity v (m/s) against ground-truth radial displacement g
    (m per frame): v = slope_per_frame * g, so sign = sign(slope) and the effective frame
    rate C_eff = |slope|. ``slope_vs_config`` is slope / (sigma C) of the configuration
    (1 when it agrees); ``residual_mm`` the RMS of v / slope - g."""

    n_points: int
    sign: int
    effective_fps: float
    slope_vs_config: float
    correlation: float
    residual_mm: float
    warnings: tuple[str, ...]
    weak: str | None = None

    @property
    def trusted(self) -> bool:
        """Whether the fit is strong enough to recommend a sign and frame rate."""
        return self.weak is None


def fit_doppler(
    velocity_mps: np.ndarray, gt_radial_m: np.ndarray, fps: float = 30.0, sign: float = 1.0, iterations: int = 20
) -> DopplerFit:
    """Robust (Huber IRLS) reduced-major-axis slope through the origin, then checks against the
    configured sign and frame rate (warn when the sign differs or C is off by > 10 %)."""
    v = np.asarray(velocity_mps, np.float64)
    g = np.asarray(gt_radial_m, np.float64)
    keep = np.isfinite(v) & np.isfinite(g)
    v, g = v[keep], g[keep]
    if len(v) < 3 or np.dot(g, g) < 1e-12:
        raise UserError("too few moving body points to fit the Doppler relation")

    def huber_slope(y, x):
        """Huber IRLS slope of y = k x through the origin."""
        k = np.dot(x, y) / np.dot(x, x)
        for _ in range(iterations):
            r = y - k * x
            c = HUBER_K * (MAD_TO_SIGMA * np.median(np.abs(r)) + 1e-12)
            w = np.where(np.abs(r) <= c, 1.0, c / np.maximum(np.abs(r), 1e-12))
            k_new = np.dot(w * x, y) / np.dot(w * x, x)
            done = abs(k_new - k) < 1e-9 * max(abs(k), 1e-12)
            k = k_new
            if done:
                break
        return k

    # both v and g are noisy (quantised Doppler, annotation error): the geometric mean of
    # the two regressions avoids the attenuation of a one-sided fit
    k_vg, k_gv = huber_slope(v, g), huber_slope(g, v)
    k = np.sign(k_vg) * np.sqrt(abs(k_vg / k_gv)) if k_gv != 0 and np.sign(k_vg) == np.sign(k_gv) else k_vg
    corr = float(np.corrcoef(v, g)[0, 1]) if np.std(v) > 0 and np.std(g) > 0 else 0.0
    sgn = 1 if k >= 0 else -1
    c_eff = abs(k)
    weak = None
    if len(v) < MIN_FIT_POINTS:
        weak = f"only {len(v)} moving body points (at least {MIN_FIT_POINTS} needed)"
    elif abs(corr) < MIN_FIT_CORRELATION:
        weak = f"|correlation| {abs(corr):.3f} is below {MIN_FIT_CORRELATION}"
    elif not PLAUSIBLE_FPS[0] <= c_eff <= PLAUSIBLE_FPS[1]:
        weak = f"effective frame rate {c_eff:.2f} is outside {PLAUSIBLE_FPS[0]:g}-{PLAUSIBLE_FPS[1]:g} frames/s"
    warnings = []
    if weak is None and sgn != int(np.sign(sign)):
        warnings.append(f"the data say Doppler sign {sgn:+d} but the configuration uses {int(np.sign(sign)):+d}")
    if weak is None and abs(c_eff - fps) > 0.1 * fps:
        warnings.append(f"the data say an effective frame rate of {c_eff:.2f} but the configuration uses C = {fps:g}")
    resid = float(np.sqrt(np.mean((v / k - g) ** 2)) * 1000.0) if k != 0 else float("nan")
    return DopplerFit(len(v), sgn, float(c_eff), float(k / (sign * fps)), corr, resid, tuple(warnings), weak)
