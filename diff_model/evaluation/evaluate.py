"""Evaluation of DiFF and the baselines on full, variable-size clouds at batch 1, with
the paper's metrics. Test-time results never use a ground-truth prior unless asked for
by name, and then say so in their name."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from diff_model.data.clouds import MAX_EVAL_POINTS, past_frames_held, subsample_cloud
from diff_model.data.pairs import open_split, require_prior
from diff_model.evaluation.history import history_markdown, history_table
from diff_model.evaluation.metrics import (
    VS_TRUTH,
    aggregate,
    confidence_masks,
    pooled_subset_metrics,
    scene_flow_metrics,
    table_ii,
)
from diff_model.evaluation.uncertainty import uncertainty_summary
from diff_model.predict.spread import spread_radius
from diff_model.predict.timing import stopwatch
from mmflow_data.errors import UserError
from mmflow_data.files import atomic_write


def evaluate(
    predictors: dict,
    shards,
    split: str = "test",
    progress: bool = True,
    max_samples: int | None = None,
    warmup: int = 2,
    evenly_spaced: bool = False,
    gt_confidence: bool = False,
) -> dict:
    """Per-sample metrics and timings of each predictor on ``split``; the aggregate of each,
    with the 95th and 99th percentiles of the per-point error. The first ``warmup``
    samples are predicted once untimed. ``max_samples`` takes the first samples, or with
    ``evenly_spaced`` samples evenly spaced over the split. ``gt_confidence``: the aggregate also
    holds the metrics on the subsets of ``metrics.confidence_masks``, pooled over returns."""

    samples, subsampled = eval_samples(predictors, shards, split, max_samples, evenly_spaced)
    masks = [confidence_masks(s) for s in samples] if gt_confidence else None
    if masks is not None and any(m is None for m in masks):
        raise UserError(
            f"{shards}: --gt-confidence needs gt_error_bound_m and label_margin_m in the shards (schema "
            "4, rigid flow rule); re-run 'mmflow prepare'"
        )
    res = {
        name: score_predictor(name, pred, samples, masks, subsampled, warmup, progress)
        for name, pred in predictors.items()
    }
    for name, pred in predictors.items():
        past = [o for o in getattr(pred, "window_offsets", ()) if o < 0]
        if past:  # a temporal model: its error, and everyone's, by the past frames its window held
            held = {(s["sequence"], int(s["k"])): past_frames_held(s, past) for s in samples}
            scored = {(m["sequence"], int(m["k"])) for m in res[name]["per_sample"]}
            per_sample = {n: r["per_sample"] for n, r in res.items()}
            res[name]["by_history"] = history_table(per_sample, {p: h for p, h in held.items() if p in scored})
    return res


def eval_samples(
    predictors: dict, shards, split: str, max_samples: int | None, evenly_spaced: bool
) -> tuple[list, int]:
    """The samples ``evaluate`` scores (each cloud cut to MAX_EVAL_POINTS, with the
    windows the predictors read), and how many pairs were cut."""
    offsets = sorted(set().union(*(getattr(p, "window_offsets", ()) for p in predictors.values())))
    ds = open_split(shards, split, window_offsets=tuple(offsets))
    for pred in predictors.values():
        if getattr(pred, "prior", None):
            require_prior(ds, pred.prior)
    n = len(ds) if max_samples is None else min(len(ds), max_samples)
    picks = np.linspace(0, len(ds) - 1, n).round().astype(int) if evenly_spaced and n < len(ds) else range(n)
    samples, subsampled = [], 0
    for i in picks:
        s, cut = subsample_cloud(ds[int(i)])
        samples.append(s)
        subsampled += cut
    if not any(np.asarray(s["flow_valid"], bool).any() for s in samples):
        raise UserError(f"{shards}: no pair of the {split} split has valid ground-truth flow to score")
    return samples, subsampled


def score_predictor(
    name: str, pred, samples: list, masks: list | None, subsampled: int, warmup: int, progress: bool
) -> dict:
    """One predictor's per-sample metrics and aggregate over ``samples`` (see ``evaluate``;
    ``masks``: each sample's confidence subsets, or None)."""
    dev = str(getattr(pred, "device", "cpu"))
    for s in samples[:warmup]:
        pred.predict(s)
    with_spread = getattr(pred, "samples", 1) > 1
    per, times, point_errors, radii, truths = [], [], [], [], []
    subsets: dict[str, list] = {}
    recorded = getattr(pred, "recorded_time_ms", None)  # a predictions file's own times, not its lookups
    for i, s in enumerate(tqdm(samples, desc=f"eval {name}", disable=not progress, leave=False)):
        with stopwatch() as ms:
            flow, std = pred.predict_spread(s) if with_spread else (pred.predict(s), None)
        times.append(ms() if recorded is None else recorded(s))
        ok = np.asarray(s["flow_valid"], bool)
        if not ok.any():
            continue
        m = scene_flow_metrics(flow[ok], s["flow"][ok])
        if "flow_true" in s:  # synthetic data: the same returns against the true motion as well
            m.update({f"{k}{VS_TRUTH}": v for k, v in scene_flow_metrics(flow[ok], s["flow_true"][ok]).items()})
        m.update(sequence=s["sequence"], k=int(s["k"]))
        per.append(m)
        point_errors.append(np.linalg.norm(flow[ok] - s["flow"][ok], axis=1) * 1000.0)
        if with_spread:
            radii.append(spread_radius(std[ok]))
            truths.append(np.asarray(s["flow"], np.float64)[ok])
        for sub, mask in (masks[i] if masks is not None else {}).items():
            subsets.setdefault(sub, []).append((flow[ok & mask], s["flow"][ok & mask]))
    agg = aggregate(per, None if None in times else times, dev)
    if all(f"epe3d_mm{VS_TRUTH}" in m for m in per):
        agg["vs_truth"] = aggregate([{k[: -len(VS_TRUTH)]: m[k] for k in m if k.endswith(VS_TRUTH)} for m in per])
        agg["vs_truth"].pop("device")
    e = np.concatenate(point_errors)
    agg.update(
        point_epe_p95_mm=float(np.percentile(e, 95)),
        point_epe_p99_mm=float(np.percentile(e, 99)),
        pairs_subsampled=subsampled,
        max_points=MAX_EVAL_POINTS,
    )
    if masks is not None:
        agg["gt_confidence"] = pooled_subset_metrics(subsets, sum(len(x) for x in point_errors))
    if with_spread:
        agg["uncertainty"] = uncertainty_summary(
            e / 1000.0, np.concatenate(radii), np.concatenate(truths), getattr(pred, "spread_scale", 1.0)
        )
    return {"per_sample": per, "aggregate": agg}


def write_report(results: dict, out_dir, title: str = "") -> tuple[Path, Path]:
    """metrics.json (every number) and table.md (Table II layout)."""
    out_dir = Path(out_dir)
    mpath = atomic_write(out_dir / "metrics.json", {"torch": torch.__version__, "methods": results})
    lines = [table_ii({k: v["aggregate"] for k, v in results.items()}, title)]
    for name, r in results.items():
        if r.get("by_history"):
            lines += ["", *history_markdown(name, r["by_history"])]
    tpath = atomic_write(out_dir / "table.md", "\n".join(lines) + "\n")
    return mpath, tpath
