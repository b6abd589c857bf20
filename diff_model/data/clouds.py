"""The clouds evaluation and prediction read: a pair's sample cut to at most
``MAX_EVAL_POINTS`` rows per cloud, the same rows for every method (the shard readers have checked
them finite)."""

from __future__ import annotations

import numpy as np

from diff_model.config import MAX_WINDOW_OFFSET

#: The most points of one cloud that evaluation predicts on: beyond it a cloud is
#: subsampled (``subsample_cloud``), since kNN and attention grow quadratically (a 98,704-
#: point frame took 48 s per prediction); mmBody's body crops hold a few hundred.
MAX_EVAL_POINTS = 8192
#: The per-point fields of a sample that follow pc1's rows, and those that follow pc2's.
PC1_FIELDS = (
    "pc1",
    "feat1",
    "flow",
    "flow_valid",
    "prior_radial",
    "prior_doppler",
    "part",
    "part_coarse",
    "raw_index",
    "flow_mesh",
    "flow_true",
    "label_margin_m",
    "gt_error_bound_m",
)
PC2_FIELDS = ("pc2", "feat2", "raw_index2")


def cloud_rows(n: int, k: int, cloud: int, max_points: int = MAX_EVAL_POINTS) -> np.ndarray:
    """The rows (n,) or (max_points,) of a cloud of ``n`` points that evaluation predicts
    on: all of them, or ``max_points`` drawn without replacement by
    ``numpy.random.default_rng([K, cloud])`` (cloud 0: frame K, 1: frame K + 1), in order."""
    if n <= max_points:
        return np.arange(n)
    return np.sort(np.random.default_rng([k, cloud]).choice(n, max_points, replace=False))


def subsample_cloud(sample: dict, max_points: int = MAX_EVAL_POINTS) -> tuple[dict, bool]:
    """The sample with each cloud cut to ``max_points`` rows when it has more: rows drawn
    without replacement by ``numpy.random.default_rng([K, cloud])``, kept in their order
    (the same rows for every method); and whether anything was cut."""
    out, cut = dict(sample), False
    for cloud, names in ((0, PC1_FIELDS), (1, PC2_FIELDS)):
        n = len(sample[names[0]])
        if n <= max_points:
            continue
        rows = cloud_rows(n, int(sample["k"]), cloud, max_points)
        out.update({f: np.asarray(sample[f])[rows] for f in names if f in sample})
        cut = True
    if "window" in sample:
        out["window"] = {}
        for o, fr in sample["window"].items():
            n = len(fr["points"])
            if n > max_points:  # a frame's window rows are the same for every pair that sees it
                rows = np.sort(
                    np.random.default_rng([int(sample["k"]) + o + MAX_WINDOW_OFFSET, 2]).choice(
                        n, max_points, replace=False
                    )
                )
                fr, cut = {f: np.asarray(v)[rows] for f, v in fr.items()}, True
            out["window"][o] = fr
    return out, cut


def past_frames_held(sample: dict, window_offsets) -> int:
    """How many of the window's past frames (offsets < 0) the sample holds: fewer than
    the window has at the start of a recording, or where frames are missing."""
    window = sample.get("window") or {}
    return sum(1 for o in window_offsets if o < 0 and window.get(o) is not None)
