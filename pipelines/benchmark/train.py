"""The benchmark's trainings: every variant of the plan trained unless finished, its
learning curve, and the time the run spent."""

from __future__ import annotations

import json
import multiprocessing
import os
from dataclasses import replace
from pathlib import Path

import click
import torch

from diff_model.config import RunOptions, load_config
from diff_model.evaluation.intervals import curve_intervals
from diff_model.training.checkpoint import CHECKPOINT, model_from_checkpoint
from diff_model.training.loop import is_finished, train_unless_finished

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


def train_variants(out: Path, shards: Path, base, plan: dict, progress: bool, jobs: int = 1):
    """Every ``plan`` entry trained (unless finished) from ``base``: name -> (model,
    config, test-time prior), their configs, and the logs of trainings run now.
    ``jobs`` > 1: the unfinished trainings run first in that many worker processes
    (``parallel_trainings``)."""
    trained, configs, train_logs = {}, {}, {}
    parallel_logs = parallel_trainings(pending_trainings(out, base, plan), shards, jobs) if jobs > 1 else {}
    for name, (over, prior) in plan.items():
        cfg = variant_config(base, over)
        source, eval_over = variant_source(name)
        run = variant_run(out, source)
        last = parallel_logs.pop(source, None) or train_unless_finished(
            shards, cfg, run, f"train {source}", RunOptions(progress=progress)
        )
        if last is not None:
            train_logs[name] = last
        model, cfg = model_from_checkpoint(run / CHECKPOINT)
        cfg = replace(cfg, **eval_over)
        trained[name] = (model, cfg, prior)
        configs[name] = cfg.to_dict()
    return trained, configs, train_logs


def pending_trainings(out: Path, base, plan: dict) -> dict:
    """source run name -> (config, run folder) of each training of ``plan`` not yet
    finished (an eval-only variant's source counted once), the longest schedules first."""
    pending = {}
    for name, (over, _) in plan.items():
        source = variant_source(name)[0]
        cfg, run = variant_config(base, over), variant_run(out, source)
        if source not in pending and not is_finished(run, cfg):
            pending[source] = (cfg, run)
    return dict(sorted(pending.items(), key=lambda item: -item[1][0].epochs))


def parallel_trainings(pending: dict, shards: Path, jobs: int) -> dict:
    """Each of ``pending`` (``pending_trainings``) trained in one of ``jobs`` worker
    processes, the cores shared out between them: on 2 cores a batch took 0.26 s in each of
    two single-thread trainings against 0.47 s in one at two threads (findings.md, "Two
    torch jobs on 2 cores"). Returns source -> its training's last log entry. Each run folder
    has one writer. A failed training stops the others at once (their epoch under way is
    lost; each resumes from its last checkpoint, as a sequential run does)."""
    if not pending:
        return {}
    threads = max(1, len(os.sched_getaffinity(0)) // jobs)
    click.echo(f"[benchmark] {len(pending)} training(s) in {jobs} processes of {threads} thread(s) each")
    logs = {}
    context = multiprocessing.get_context("spawn")  # a fresh torch in each worker, never a forked thread pool
    tasks = [(source, cfg, run, shards) for source, (cfg, run) in pending.items()]
    with context.Pool(jobs, initializer=torch.set_num_threads, initargs=(threads,)) as pool:  # exit: terminate
        for done, (source, last) in enumerate(pool.imap_unordered(_train_one, tasks), 1):
            logs[source] = last
            click.echo(f"[benchmark] trained {source} ({done}/{len(tasks)})")
    return logs


def _train_one(task: tuple) -> tuple[str, dict | None]:
    """A worker's training: (source, config, run folder, shards) -> (source, its last log entry)."""
    source, cfg, run, shards = task
    return source, train_unless_finished(shards, cfg, run, f"train {source}", RunOptions(progress=False))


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
