"""The spread of K flows sampled from one pair's noisy starts: their mean, per-axis
standard deviation and spread radius, the prediction and its uncertainty."""

from __future__ import annotations

import numpy as np


def spread_radius(std: np.ndarray) -> np.ndarray:
    """The spread radius s (N,) of per-axis standard deviations (N, 3): the root mean of
    the three variances."""
    return np.sqrt((np.asarray(std, np.float64) ** 2).mean(axis=-1))


def spread(flows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """flows (K, N, 3) m -> mean (N, 3), per-axis standard deviation (N, 3) over the K
    samples (ddof 1; zero for K = 1), and the spread radius s (N,) = sqrt(mean of the
    three variances)."""
    flows = np.asarray(flows, np.float64)
    mean = flows.mean(axis=0)
    std = flows.std(axis=0, ddof=1) if len(flows) > 1 else np.zeros_like(mean)
    return mean, std, spread_radius(std)
