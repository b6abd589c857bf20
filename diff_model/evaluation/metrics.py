"""Scene-flow metrics as the DiFF paper defines them: per sample, then averaged over samples."""

from __future__ import annotations

import numpy as np

from mmflow_data.confidence import LABEL_RISK_MARGIN_M
from mmflow_data.markdown import table
from mmflow_data.skeleton import PART_NAMES, PART_PARENT, mirror_permutation

EPE_BINS_MM = (0.0, 1.0, 10.0, 100.0, 1000.0, np.inf)
EPE_BIN_NAMES = ("0-1 mm", "1-10 mm", "10-100 mm", "100-1000 mm", ">1000 mm")


#: The suffix of a per-sample metric scored against the synthetic truth (``flow_true``)
#: instead of the annotation; an aggregate holds them under ``vs_truth``.
VS_TRUTH = "_vs_truth"


def scene_flow_metrics(pred_flow: np.ndarray, gt_flow: np.ndarray) -> dict:
    """One sample, (N, 3) arrays in metres: EPE3D (mm), Acc3D Strict (share of points with
    error <= 0.025 m or relative error <= 2.5 %) and Relax (0.05 m / 5 %), in percent."""
    pred, gt = np.asarray(pred_flow, np.float64), np.asarray(gt_flow, np.float64)
    if pred.shape != gt.shape or pred.ndim != 2 or pred.shape[1] != 3:
        raise ValueError(f"flows must both be (N, 3), got {pred.shape} and {gt.shape}")
    if len(gt) == 0:
        raise ValueError("cannot score an empty sample")
    err = np.linalg.norm(pred - gt, axis=1)
    rel = err / np.maximum(np.linalg.norm(gt, axis=1), 1e-12)
    return {
        "epe3d_mm": float(err.mean() * 1000.0),
        "acc3d_strict": float(np.mean((err <= 0.025) | (rel <= 0.025)) * 100.0),
        "acc3d_relax": float(np.mean((err <= 0.05) | (rel <= 0.05)) * 100.0),
    }


def aggregate(per_sample: list[dict], times_ms: list[float] | None = None, device: str = "cpu") -> dict:
    """Means over samples, the per-sample EPE3D distribution over EPE_BINS_MM (percent of
    samples) and the mean inference time per sample with its device."""
    if not per_sample:
        raise ValueError("no samples to aggregate")
    epe = np.array([m["epe3d_mm"] for m in per_sample])
    hist = np.histogram(epe, bins=EPE_BINS_MM)[0] / len(epe) * 100.0
    out = {
        "samples": len(per_sample),
        "epe3d_mm": float(epe.mean()),
        "acc3d_strict": float(np.mean([m["acc3d_strict"] for m in per_sample])),
        "acc3d_relax": float(np.mean([m["acc3d_relax"] for m in per_sample])),
        "epe3d_distribution": dict(zip(EPE_BIN_NAMES, hist.tolist())),
        "device": device,
    }
    if times_ms:
        out["time_ms"] = float(np.mean(times_ms))
    return out


def table_ii(rows: dict[str, dict], title: str = "") -> str:
    """A Markdown table in the layout of the paper's Table II."""
    head = ["Model", "EPE3D (mm) ↓", "Acc3D Strict (%) ↑", "Acc3D Relax (%) ↑", *EPE_BIN_NAMES, "Time (ms) ↓"]
    body = [
        [name, f"{m['epe3d_mm']:.2f}", f"{m['acc3d_strict']:.2f}", f"{m['acc3d_relax']:.2f}"]
        + [f"{m['epe3d_distribution'][b]:.2f}" for b in EPE_BIN_NAMES]
        + [f"{m['time_ms']:.2f}" if "time_ms" in m else "–"]
        for name, m in rows.items()
    ]
    return "\n".join(([f"**{title}**", ""] if title else []) + table(head, body))


def segmentation_accuracy(predicted: list[np.ndarray], truth: list[np.ndarray], names: list[str]) -> dict:
    """Part labels against the annotation's, pooled over every point of every sample:
    the overall share correct and, per part of ``names`` present in the truth, its
    recall (share of its points labelled so), in percent, with its number of points;
    the confusion matrix (row: annotated part, column: predicted part, point counts, in
    the order of ``names``) and how its errors split (``label_error_split``)."""
    pred = np.concatenate([np.asarray(p, np.int64) for p in predicted])
    true = np.concatenate([np.asarray(t, np.int64) for t in truth])
    if pred.shape != true.shape:
        raise ValueError(f"{len(pred)} predicted labels for {len(true)} points")
    per_part = {
        names[c]: {"recall": float(np.mean(pred[true == c] == c) * 100.0), "points": int(np.sum(true == c))}
        for c in np.unique(true)
        if c < len(names)
    }
    known = (true < len(names)) & (pred < len(names)) & (true >= 0) & (pred >= 0)
    confusion = np.zeros((len(names), len(names)), np.int64)
    np.add.at(confusion, (true[known], pred[known]), 1)
    return {
        "accuracy": float(np.mean(pred == true) * 100.0),
        "points": int(len(true)),
        "per_part": per_part,
        "names": list(names),
        "confusion": confusion.tolist(),
        "error_split": label_error_split(confusion, names),
    }


def label_error_split(confusion: np.ndarray, names: list[str]) -> dict:
    """Where the wrong labels of a (P, P) confusion matrix (row: annotated part, column:
    predicted) went, in percent of the wrong labels: to a *neighbour* (the annotated part's
    parent or child in the kinematic tree, ``mmflow_data.skeleton.PART_PARENT``), to the
    *mirror* part (left <-> right), or *elsewhere*; with the count of wrong labels. Parts
    not in the skeleton's table have no neighbours."""
    c = np.asarray(confusion, np.int64)
    neighbour = np.zeros_like(c, bool)
    for i, name in enumerate(names):
        parent = PART_PARENT[PART_NAMES.index(name)] if name in PART_NAMES else -1
        if parent >= 0 and PART_NAMES[parent] in names:
            j = names.index(PART_NAMES[parent])
            neighbour[i, j] = neighbour[j, i] = True
    mirror = np.zeros_like(c, bool)
    perm = mirror_permutation(names)
    mirror[np.arange(len(names)), perm] = perm != np.arange(len(names))
    wrong = c * (1 - np.eye(len(names), dtype=np.int64))
    total = int(wrong.sum())
    share = (lambda m: float(wrong[m].sum() / total * 100.0)) if total else (lambda m: 0.0)
    return {
        "wrong": total,
        "neighbour": share(neighbour),
        "mirror": share(mirror),
        "elsewhere": share(~neighbour & ~mirror),
    }


def top_confusions(seg: dict, count: int = 6) -> list[tuple[str, str, float]]:
    """The ``count`` most frequent wrong labels of a ``segmentation_accuracy`` result:
    (annotated part, predicted part, percent of the annotated part's points)."""
    c, names = np.asarray(seg["confusion"], np.float64), seg["names"]
    rows = c.sum(axis=1, keepdims=True)
    wrong = np.where(np.eye(len(names), dtype=bool), 0.0, c)
    order = np.argsort(-wrong, axis=None)[:count]
    return [
        (names[i], names[j], float(c[i, j] / rows[i, 0] * 100.0))
        for i, j in (np.unravel_index(o, c.shape) for o in order)
        if wrong[i, j] > 0
    ]


#: ``eval --gt-confidence``: a return whose gt_error_bound_m is at most this (m) has
#: trusted ground truth. 2 mm is about a third of the measured Doppler prior's EPE3D on
#: the synthetic benchmark (7.4 mm), so a method's error there is its own, not the label's.
TRUSTED_BOUND_M = 0.002


def confidence_masks(sample: dict) -> dict[str, np.ndarray] | None:
    """The subsets of a sample's returns (N,) that ``eval --gt-confidence`` scores apart:
    trusted and untrusted ground truth (gt_error_bound_m against TRUSTED_BOUND_M), and
    mislabel-prone and clear labels (label_margin_m against
    ``mmflow_data.confidence.LABEL_RISK_MARGIN_M``); None without both fields."""

    if "gt_error_bound_m" not in sample or "label_margin_m" not in sample:
        return None
    bound, margin = np.asarray(sample["gt_error_bound_m"]), np.asarray(sample["label_margin_m"])
    b, m = f"{TRUSTED_BOUND_M * 1000:g} mm", f"{LABEL_RISK_MARGIN_M * 100:g} cm"
    return {
        f"bound <= {b} (trusted)": bound <= TRUSTED_BOUND_M,
        f"bound > {b}": bound > TRUSTED_BOUND_M,
        f"label margin < {m} (mislabel-prone)": margin < LABEL_RISK_MARGIN_M,
        f"label margin >= {m}": margin >= LABEL_RISK_MARGIN_M,
    }


def pooled_subset_metrics(errors: dict[str, list[tuple[np.ndarray, np.ndarray]]], total: int) -> dict:
    """Metrics pooled over the returns of each subset (its (prediction, truth) rows of
    every pair, (n, 3) m), with its number of returns and share (%) of ``total``."""
    out = {}
    for name, rows in errors.items():
        pred = np.concatenate([p for p, _ in rows]) if rows else np.zeros((0, 3))
        gt = np.concatenate([g for _, g in rows]) if rows else np.zeros((0, 3))
        out[name] = {
            "returns": int(len(gt)),
            "share_pct": float(len(gt) / max(total, 1) * 100.0),
            **(scene_flow_metrics(pred, gt) if len(gt) else {}),
        }
    return out


def confidence_table(methods: dict[str, dict]) -> str:
    """Markdown: EPE3D (mm) and Acc3D Strict (%) of each method (its aggregate's
    ``gt_confidence``) on each subset, pooled over returns."""
    names = [n for n, agg in methods.items() if "gt_confidence" in agg]
    if not names:
        return ""
    subsets = methods[names[0]]["gt_confidence"]
    body = []
    for sub, first in subsets.items():
        cells = [
            f"{methods[n]['gt_confidence'][sub]['epe3d_mm']:.2f} / "
            f"{methods[n]['gt_confidence'][sub]['acc3d_strict']:.2f}"
            if "epe3d_mm" in methods[n]["gt_confidence"][sub]
            else "–"
            for n in names
        ]
        body.append([sub, f"{first['share_pct']:.1f}", *cells])
    return "\n".join(table(["returns", "share (%)", *(f"{n} EPE3D / Strict" for n in names)], body))
