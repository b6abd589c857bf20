"""DiFF's predictive uncertainty, as pure functions on arrays: the spread of K flows
sampled from K start states S_0 = prior + N(0, sigma^2 I), and how well that spread is
calibrated against the ground truth.

Nominal coverage: for an isotropic 3D Gaussian error with per-axis standard deviation s,
|e| / s follows the chi distribution with 3 degrees of freedom, so a ball of radius k s
holds the truth with probability chi3.cdf(k) = P(3/2, k^2 / 2), the regularised lower
incomplete gamma function: 19.9 % at k = 1 and 73.9 % at k = 2. The spread's radius here
is that s, the root mean of the three per-axis variances.
"""

from __future__ import annotations

import numpy as np

# scipy.special, not scipy.stats: every evaluation imports this module, and scipy.stats
# takes 1-2.5 s to import where scipy.special is already loaded (by scipy.spatial)
from scipy.special import gammainc, gammaincinv

from mmflow_data.files import atomic_write
from mmflow_data.plotting import pyplot

#: The radii (multiples of the spread) at which coverage is reported; 1 and 2 sigma first.
COVERAGE_SIGMAS = (1.0, 2.0, 0.5, 1.5, 3.0, 4.0)
#: The reliability plot's multiples of the spread.
RELIABILITY_SIGMAS = tuple(np.round(np.linspace(0.25, 5.0, 20), 2))


def nominal_coverage(k_sigma) -> np.ndarray:
    """The share of an isotropic 3D Gaussian inside k standard deviations: chi3.cdf(k)."""
    return gammainc(1.5, np.asarray(k_sigma, np.float64) ** 2 / 2.0)


def chi3_median() -> float:
    """The median of the chi distribution with 3 degrees of freedom (1.538): the k at
    which P(3/2, k^2 / 2) = 1/2."""
    return float(np.sqrt(2.0 * gammaincinv(1.5, 0.5)))


def coverage(errors_m: np.ndarray, radius_m: np.ndarray, k_sigma, scale: float = 1.0) -> np.ndarray:
    """The share of points whose error |prediction - truth| is within k x scale x radius,
    for each k of ``k_sigma``."""
    e, r = np.asarray(errors_m, np.float64), np.asarray(radius_m, np.float64) * scale
    return np.array([float(np.mean(e <= k * r)) for k in np.atleast_1d(k_sigma)])


def calibration_scale(errors_m: np.ndarray, radius_m: np.ndarray) -> float:
    """The factor c that makes c x radius calibrated at the median: the median of
    |e| / radius over the chi3 median (1.538), so that half of the points lie within
    1.538 c radius. Fit it on validation subjects, never on the test subjects."""
    r = np.asarray(radius_m, np.float64)
    ok = r > 0
    if not ok.any():
        raise ValueError("every spread is zero: nothing to scale (K = 1, or sigma = 0)")
    return float(np.median(np.asarray(errors_m, np.float64)[ok] / r[ok]) / chi3_median())


def auroc(scores: np.ndarray, positives: np.ndarray) -> float | None:
    """The area under the ROC curve of ``scores`` ranking the ``positives`` (bool) above the
    rest: the Mann-Whitney U over n_pos n_neg, ties counted half. None when either
    class is empty."""
    s, y = np.asarray(scores, np.float64), np.asarray(positives, bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    neg = np.sort(s[~y])
    below = np.searchsorted(neg, s[y], side="left")  # negatives each positive outranks
    ties = np.searchsorted(neg, s[y], side="right") - below  # and those it ties, counted half
    return float((below.sum() + 0.5 * ties.sum()) / (n_pos * n_neg))


def fails_strict(errors_m: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Points that fail Acc3D Strict: error above 0.025 m and above 2.5 % of |truth|."""
    norm = np.linalg.norm(np.asarray(truth, np.float64), axis=-1)
    return (errors_m > 0.025) & (errors_m > 0.025 * norm)


def uncertainty_summary(errors_m: np.ndarray, radius_m: np.ndarray, truth: np.ndarray, scale: float = 1.0) -> dict:
    """Everything a report says about a spread on N points: mean and median radius (mm),
    coverage at ``COVERAGE_SIGMAS`` against the nominal, the reliability curve, the
    median-calibration factor, and the AUROC of the radius for points failing Acc3D
    Strict (with their number)."""
    fails = fails_strict(errors_m, truth)
    ks = np.array(COVERAGE_SIGMAS)
    return {
        "points": int(len(errors_m)),
        "scale": scale,
        "radius_mean_mm": float(np.mean(radius_m) * 1000.0),
        "radius_median_mm": float(np.median(radius_m) * 1000.0),
        "coverage": {
            f"{k:g}sigma": {"observed": float(o), "nominal": float(n)}
            for k, o, n in zip(ks, coverage(errors_m, radius_m, ks, scale), nominal_coverage(ks))
        },
        "reliability": {
            "sigmas": list(map(float, RELIABILITY_SIGMAS)),
            "observed": coverage(errors_m, radius_m, RELIABILITY_SIGMAS, scale).tolist(),
            "nominal": nominal_coverage(RELIABILITY_SIGMAS).tolist(),
        },
        "median_calibration_factor": (calibration_scale(errors_m, radius_m * scale) if np.any(radius_m > 0) else None),
        "strict_failures": int(fails.sum()),
        "auroc_strict_failure": auroc(radius_m, fails),
    }


def reliability_plot(curves: dict[str, dict], out_png, title: str = "observed coverage") -> object:
    """Observed against nominal coverage of the spread's balls, one line per entry of
    ``curves`` (label -> the ``reliability`` dict of ``uncertainty_summary``), with the
    diagonal of a calibrated spread; written atomically as PNG, its path returned."""

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(4.5, 4))
    for label, rel in curves.items():
        ax.plot(rel["nominal"], rel["observed"], marker="o", ms=3, label=label)
    ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls="--", label="calibrated")
    ax.set(xlabel="nominal coverage (3D Gaussian)", ylabel=title, xlim=(0, 1), ylim=(0, 1))
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_write(out_png, lambda tmp: fig.savefig(tmp, format="png", dpi=100))
    plt.close(fig)
    return out_png
