"""The benchmark's side measurements, each on a split of its own: where DiFF-T's sampler
should stop (validation), how long the part track's window should be (validation), and
DiFF's spread over several starts (test, with its scale fitted on validation)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from diff_model.evaluation.evaluate import evaluate
from diff_model.evaluation.intervals import paired_against
from diff_model.model.rigid import TwistPrior
from diff_model.predict.baselines import DopplerPrior, PartMeanTrack, PartTrack
from diff_model.predict.methods import predictor_for
from diff_model.predict.predictors import TemporalPredictor

from .plan import (
    CAUSAL_LENGTHS,
    CENTRED_LENGTHS,
    END_TIMES,
    RIGID_RIDGES_M2,
    RIGID_WINDOWS,
    SPREAD_PAIRS,
    SPREAD_SAMPLES,
    window_offsets,
)


def probe(preds: dict, shards: Path, split: str, max_samples: int | None) -> dict:
    """``evaluate`` as every probe calls it: quietly, on ``max_samples`` evenly spaced pairs of
    ``split`` (None: all), no warm-up pair (the probes report errors, not times)."""
    return evaluate(preds, shards, split, progress=False, max_samples=max_samples, evenly_spaced=True, warmup=0)


def scored_end_times(models: dict, shards: Path, split: str = "val", max_samples: int | None = None) -> dict:
    """name -> {str(end_time) | "doppler": per-pair rows} of each temporal model of ``models``
    (name -> (model, cfg)) with its sampler stopped at each end time (0: its track start
    alone), beside the measured Doppler prior, all on the same pairs of ``split``
    (``max_samples`` evenly spaced pairs; None: all)."""
    out = {}
    for name, (model, cfg) in models.items():
        preds = {
            str(t): TemporalPredictor(model, cfg, steps=0) if t == 0 else TemporalPredictor(model, cfg, end_time=t)
            for t in END_TIMES
        }
        scored = probe({**preds, "doppler": DopplerPrior()}, shards, split, max_samples)
        out[name] = {n: r["per_sample"] for n, r in scored.items()}
    return out


def end_time_summary(scored: dict, split: str) -> dict:
    """name -> [{end_time, epe3d_mm, ratio_to_prior, over_start}] of ``scored_end_times``'s
    rows; ``over_start`` is the EPE3D ratio to the track start (t = 0) with its paired interval
    over the split's subjects (None at t = 0)."""
    out = {"split": split}
    for name, per_sample in scored.items():
        epe = {n: float(np.mean([r["epe3d_mm"] for r in rows])) for n, rows in per_sample.items()}
        out[name] = [
            {
                "end_time": t,
                "epe3d_mm": epe[str(t)],
                "ratio_to_prior": epe[str(t)] / epe["doppler"],
                "over_start": paired_against(per_sample, str(t), str(0.0), ratio=True) if t else None,
            }
            for t in END_TIMES
        ]
    return out


def end_time_curves(models: dict, shards: Path, split: str = "val", max_samples: int | None = None) -> dict:
    """``end_time_summary`` of ``scored_end_times``: each model's curve over the end times."""
    return end_time_summary(scored_end_times(models, shards, split, max_samples), split)


def twin_ratios(scored: dict, twins: dict[str, str]) -> list[dict]:
    """Each run of ``twins`` (run -> its twin, both names of ``scored_end_times``) over its
    twin on the same pairs: its start (t = 0) over the twin's start and its end (t = 1) over
    the twin's end, each with its paired interval over the subjects.
    -> [{run, twin, start, end}], each ratio {value, ci95}."""
    first, last = str(END_TIMES[0]), str(END_TIMES[-1])
    return [
        {
            "run": run,
            "twin": twin,
            **{
                key: paired_against({"run": scored[run][t], "twin": scored[twin][t]}, "run", "twin", ratio=True)
                for key, t in (("start", first), ("end", last))
            },
        }
        for run, twin in twins.items()
    ]


def window_curve(shards: Path, split: str = "val", parts: int = 20, max_samples: int | None = None) -> dict:
    """protocol -> [{frames, offsets, epe3d_mm, ratio_to_prior}] of the oracle part track
    on ``split``, every window scored on the same pairs as the prior."""
    out = {"split": split}
    for protocol, lengths in (("causal", CAUSAL_LENGTHS), ("centred", CENTRED_LENGTHS)):
        preds = {n: PartTrack(window_offsets(protocol, n), parts) for n in lengths}
        res = probe({**{str(n): p for n, p in preds.items()}, "doppler": DopplerPrior()}, shards, split, max_samples)
        prior = res["doppler"]["aggregate"]["epe3d_mm"]
        out[protocol] = [
            {
                "frames": n,
                "offsets": list(preds[n].window_offsets),
                "epe3d_mm": res[str(n)]["aggregate"]["epe3d_mm"],
                "ratio_to_prior": res[str(n)]["aggregate"]["epe3d_mm"] / prior,
            }
            for n in lengths
        ]
        out["pairs"] = res["doppler"]["aggregate"]["samples"]
    return out


def rigid_track_curve(shards: Path, split: str = "val", parts: int = 20, max_samples: int | None = None) -> dict:
    """What each part's rotation, fitted to frame K's Doppler, adds to the part track, on
    the annotation's own labels (``PartTrack`` with a ``TwistPrior``), for each ridge of
    RIGID_RIDGES_M2 and each window of RIGID_WINDOWS; beside the track without rotation and
    the track with a perfect per-part translation, every row on the same pairs of ``split``.
    -> {split, pairs, perfect_translation, protocol -> {translation, ridges: [{ridge_m2,
    epe3d_mm, ratio_to_prior}]}}, EPE3Ds in mm."""
    preds = {"doppler": DopplerPrior(), "perfect": PartMeanTrack()}
    for protocol, offsets in RIGID_WINDOWS.items():
        preds[protocol] = PartTrack(offsets, parts)
        preds.update(
            {
                f"{protocol} {r:g}": PartTrack(offsets, parts, twist=TwistPrior(rotation_ridge_m2=r))
                for r in RIGID_RIDGES_M2
            }
        )
    res = probe(preds, shards, split, max_samples)
    epe = {n: r["aggregate"]["epe3d_mm"] for n, r in res.items()}

    def row(name: str) -> dict:
        return {"epe3d_mm": epe[name], "ratio_to_prior": epe[name] / epe["doppler"]}

    out = {"split": split, "pairs": res["doppler"]["aggregate"]["samples"], "perfect_translation": row("perfect")}
    for protocol in RIGID_WINDOWS:
        ridges = [{"ridge_m2": r, **row(f"{protocol} {r:g}")} for r in RIGID_RIDGES_M2]
        out[protocol] = {"translation": row(protocol), "ridges": ridges}
    return out


def spread_study(model, cfg, shards: Path, samples=SPREAD_SAMPLES, pairs: int = SPREAD_PAIRS) -> dict:
    """EPE3D and time of the K-sample mean for each K of ``samples`` on ``pairs`` test
    pairs; the spread's calibration at the largest K, raw and with the median
    calibration factor fitted on as many validation pairs."""
    k_max = max(samples)
    val = probe({"val": predictor_for(model, cfg, "doppler", samples=k_max)}, shards, "val", pairs)
    scale = val["val"]["aggregate"]["uncertainty"]["median_calibration_factor"]
    preds = {f"K={k}": predictor_for(model, cfg, "doppler", samples=k) for k in samples}
    preds["calibrated"] = predictor_for(model, cfg, "doppler", samples=k_max, spread_scale=scale or 1.0)
    res = evaluate(preds, shards, "test", progress=False, max_samples=pairs, evenly_spaced=True, warmup=1)
    rows = {
        name: {key: r["aggregate"].get(key) for key in ("epe3d_mm", "acc3d_strict", "time_ms", "uncertainty")}
        for name, r in res.items()
    }
    per_sample = {name: r["per_sample"] for name, r in res.items()}
    for k in samples:
        if k != 1 and 1 in samples:  # the K-sample mean against one sample, paired over test subjects
            rows[f"K={k}"]["ratio_to_one"] = paired_against(per_sample, f"K={k}", "K=1", ratio=True)
    return {"pairs": pairs, "sigma_m": cfg.sigma, "samples": list(samples), "val_scale": scale, "rows": rows}
