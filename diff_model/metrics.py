"""Scene-flow metrics as the DiFF paper defines them: per sample, then averaged over samples."""
from __future__ import annotations

import numpy as np

EPE_BINS_MM = (0.0, 1.0, 10.0, 100.0, 1000.0, np.inf)
EPE_BIN_NAMES = ("0-1 mm", "1-10 mm", "10-100 mm", "100-1000 mm", ">1000 mm")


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
    return {"epe3d_mm": float(err.mean() * 1000.0),
            "acc3d_strict": float(np.mean((err <= 0.025) | (rel <= 0.025)) * 100.0),
            "acc3d_relax": float(np.mean((err <= 0.05) | (rel <= 0.05)) * 100.0)}


def aggregate(per_sample: list[dict], times_ms: list[float] | None = None, device: str = "cpu") -> dict:
    """Means over samples, the per-sample EPE3D distribution over EPE_BINS_MM (percent of
    samples) and the mean inference time per sample with its device."""
    if not per_sample:
        raise ValueError("no samples to aggregate")
    epe = np.array([m["epe3d_mm"] for m in per_sample])
    hist = np.histogram(epe, bins=EPE_BINS_MM)[0] / len(epe) * 100.0
    out = {"samples": len(per_sample), "epe3d_mm": float(epe.mean()),
           "acc3d_strict": float(np.mean([m["acc3d_strict"] for m in per_sample])),
           "acc3d_relax": float(np.mean([m["acc3d_relax"] for m in per_sample])),
           "epe3d_distribution": dict(zip(EPE_BIN_NAMES, hist.tolist())), "device": device}
    if times_ms:
        out["time_ms"] = float(np.mean(times_ms))
    return out


def table_ii(rows: dict[str, dict], title: str = "") -> str:
    """A Markdown table in the layout of the paper's Table II."""
    head = ["Model", "EPE3D (mm) ↓", "Acc3D Strict (%) ↑", "Acc3D Relax (%) ↑", *EPE_BIN_NAMES, "Time (ms) ↓"]
    lines = ([f"**{title}**", ""] if title else []) + ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, m in rows.items():
        d = m["epe3d_distribution"]
        t = f"{m['time_ms']:.2f}" if "time_ms" in m else "–"
        lines.append(f"| {name} | {m['epe3d_mm']:.2f} | {m['acc3d_strict']:.2f} | {m['acc3d_relax']:.2f} | "
                     + " | ".join(f"{d[b]:.2f}" for b in EPE_BIN_NAMES) + f" | {t} |")
    return "\n".join(lines)


def segmentation_accuracy(predicted: list[np.ndarray], truth: list[np.ndarray], names: list[str]) -> dict:
    """Part labels against the annotation's, pooled over every point of every sample:
    the overall share correct and, per part of ``names`` present in the truth, its
    recall (share of its points labelled so), in percent, with its number of points."""
    pred = np.concatenate([np.asarray(p, np.int64) for p in predicted])
    true = np.concatenate([np.asarray(t, np.int64) for t in truth])
    if pred.shape != true.shape:
        raise ValueError(f"{len(pred)} predicted labels for {len(true)} points")
    per_part = {names[c]: {"recall": float(np.mean(pred[true == c] == c) * 100.0), "points": int(np.sum(true == c))}
                for c in np.unique(true) if c < len(names)}
    return {"accuracy": float(np.mean(pred == true) * 100.0), "points": int(len(true)), "per_part": per_part}
