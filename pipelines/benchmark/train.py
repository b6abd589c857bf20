"""The benchmark's trainings: every variant of the plan trained unless finished, its
learning curve, and the time the run spent."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from diff_model.config import RunOptions, load_config
from diff_model.evaluation.intervals import curve_intervals
from diff_model.training.checkpoint import CHECKPOINT, model_from_checkpoint
from diff_model.training.loop import train_unless_finished

from .plan import LOG_VAL_SAMPLES, SEED_RUN, BenchmarkPlan, variant_config, variant_run, variant_source


def base_config(plan: BenchmarkPlan):
    """The config every trained method overrides: the plan's, validating on the
    validation subjects (never the test subjects) after every epoch for the learning
    curves; the last checkpoint is evaluated."""
    return load_config(
        plan.config,
        epochs=plan.epochs,
        seed=plan.seed,
        val_split="val",
        val_max_samples=LOG_VAL_SAMPLES,
        stop_when_flat=plan.stop_when_flat,
        flat_window=plan.flat_window,
    )


def train_variants(out: Path, shards: Path, base, plan: dict, progress: bool):
    """Every ``plan`` entry trained (unless finished) from ``base``: name -> (model,
    config, test-time prior), their configs, and the logs of trainings run now."""
    trained, configs, train_logs = {}, {}, {}
    for name, (over, prior) in plan.items():
        cfg = variant_config(base, over)
        source, eval_over = variant_source(name)
        run = variant_run(out, source)
        last = train_unless_finished(shards, cfg, run, f"train {source}", RunOptions(progress=progress))
        if last is not None:
            train_logs[name] = last
        model, cfg = model_from_checkpoint(run / CHECKPOINT)
        cfg = replace(cfg, **eval_over)
        trained[name] = (model, cfg, prior)
        configs[name] = cfg.to_dict()
    return trained, configs, train_logs


def run_curves(out: Path, runs: dict) -> dict[str, list[dict]]:
    """Each run's training log (its epochs), the full model's extra seeds left out."""
    return {
        name: [
            json.loads(x)
            for x in (variant_run(out, variant_source(name)[0]) / "metrics.jsonl").read_text().splitlines()
        ]
        for name in runs
        if not name.startswith(SEED_RUN)
    }


def curve_summaries(curves: dict[str, list[dict]]) -> dict:
    """Each run's validation curve as results.json keeps it, and its intervals."""
    kept = ("epoch", "samples_seen", "loss", "val_epe3d_mm", "val_doppler_epe3d_mm")
    return {
        "learning_curves": {n: [{k: e.get(k) for k in kept} for e in c] for n, c in curves.items()},
        "curve_intervals": {n: curve_intervals(c) for n, c in curves.items()},
    }


def run_time(out: Path, seconds: float) -> dict:
    """This invocation's seconds and the total over every invocation of the run in ``out``
    (a resumed run keeps the time its earlier invocations spent training). An invocation
    stopped before it wrote results.json still counts its training: the total is at least
    this invocation plus the training epochs' time in the runs' metrics logs."""
    before = out / "results.json"
    prev = json.loads(before.read_text()) if before.exists() else {}
    total = prev.get("seconds_total", prev.get("seconds", 0.0)) + seconds
    return {
        "seconds": seconds,
        "seconds_total": max(total, seconds + logged_training_seconds(out)),
        "invocations": prev.get("invocations", 1 if prev else 0) + 1,
    }


def logged_training_seconds(out: Path) -> float:
    """Seconds of every training epoch logged under ``out/runs`` (samples / samples per s)."""
    total = 0.0
    for log in Path(out).glob("runs/*/metrics.jsonl"):
        prev_seen = 0
        for line in log.read_text().splitlines():
            e = json.loads(line)
            if e.get("samples_per_s"):
                total += (e["samples_seen"] - prev_seen) / e["samples_per_s"]
            prev_seen = e["samples_seen"]
    return total
