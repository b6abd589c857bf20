"""What a flow network does to its start: its correction d = S_1 - S_0 against the start's
own error e = F - S_0 (F the annotated flow), pooled over points. Split about each point's
line of sight r = x / |x| (the radar at the origin), since the Doppler measures the radial
share and the track the tangential one.

    alpha = sum d.e / sum |e|^2        share of the start's error the correction removes along it
    size = sqrt(sum |d|^2 / sum |e|^2) the correction's size against the start's error
    best_scale = sum d.e / sum |d|^2   the scale of d that would fit F best (1: sized right)

alpha / size is the pooled cosine between d and e: a correction that points across the error
removes little whatever its size. Radial and tangential sums add up: d.e = d_r.e_r + d_t.e_t."""

from __future__ import annotations

import numpy as np

#: The sums ``correction_sums`` returns and ``correction_summary`` reads (adding them over pairs pools them).
CORRECTION_SUMS = ("e_e", "d_d", "d_e", "radial_e_e", "radial_d_e", "points", "improved")


def correction_sums(start: np.ndarray, end: np.ndarray, flow: np.ndarray, xyz: np.ndarray) -> dict[str, float]:
    """The pooled sums of one pair: ``start``, ``end``, ``flow`` (N, 3) m (the start, the
    network's end and the annotated flow), ``xyz`` (N, 3) m the points in the radar's frame,
    valid points only; ``improved`` counts the points whose end error is below their start's."""
    e, d = np.asarray(flow - start, np.float64), np.asarray(end - start, np.float64)
    norm = np.linalg.norm(xyz, axis=1, keepdims=True)
    r = np.divide(xyz, norm, out=np.zeros_like(xyz, dtype=np.float64), where=norm > 0)
    e_r, d_r = (e * r).sum(1), (d * r).sum(1)
    return {
        "e_e": float((e * e).sum()),
        "d_d": float((d * d).sum()),
        "d_e": float((d * e).sum()),
        "radial_e_e": float((e_r * e_r).sum()),
        "radial_d_e": float((d_r * e_r).sum()),
        "points": float(len(e)),
        "improved": float((np.linalg.norm(e - d, axis=1) < np.linalg.norm(e, axis=1)).sum()),
    }


def _ratio(num: float, den: float) -> float | None:
    return num / den if den > 0 else None


def correction_summary(sums: dict[str, float]) -> dict[str, float | None]:
    """The pooled ratios of the module's docstring from summed ``correction_sums`` (None where a
    denominator is 0: no start error, or no correction); ``radial_share``: the radial share of
    the start's squared error; ``points_improved``: the share of points the correction improved."""
    tangential_e_e = sums["e_e"] - sums["radial_e_e"]
    size = _ratio(sums["d_d"], sums["e_e"])
    return {
        "alpha": _ratio(sums["d_e"], sums["e_e"]),
        "size": None if size is None else float(np.sqrt(size)),
        "best_scale": _ratio(sums["d_e"], sums["d_d"]),
        "radial_share": _ratio(sums["radial_e_e"], sums["e_e"]),
        "alpha_radial": _ratio(sums["radial_d_e"], sums["radial_e_e"]),
        "alpha_tangential": _ratio(sums["d_e"] - sums["radial_d_e"], tangential_e_e),
        "points_improved": _ratio(sums["improved"], sums["points"]),
    }
