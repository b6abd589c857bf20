"""Baselines behind one predict interface: ``predict(sample) -> flow (N, 3)`` in metres,
where ``sample`` is a shard sample dict. Evaluated by the same metrics code as DiFF."""
from __future__ import annotations

import numpy as np


class ZeroFlow:
    name = "zero"

    def predict(self, sample: dict) -> np.ndarray:
        return np.zeros_like(sample["pc1"], dtype=np.float64)


class DopplerPrior:
    """The measured Doppler prior alone (alpha * sigma * v / C along the line of sight)."""

    name = "doppler"

    def predict(self, sample: dict) -> np.ndarray:
        return np.asarray(sample["prior_doppler"], np.float64)


class NearestTarget:
    """Flow to the nearest point of the target cloud."""

    name = "nearest"

    def predict(self, sample: dict) -> np.ndarray:
        from scipy.spatial import cKDTree

        p, q = np.asarray(sample["pc1"], np.float64), np.asarray(sample["pc2"], np.float64)
        _, idx = cKDTree(q).query(p)
        return q[idx] - p


UNTRAINED = {"zero": ZeroFlow, "doppler": DopplerPrior, "nearest": NearestTarget}
