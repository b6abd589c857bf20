"""The reproduction harness: a fixed-seed synthetic mmBody, DiFF and its ablations, FLOT
and the untrained baselines trained and evaluated under one protocol; Table II- and
Table III-style tables, the cumulative EPE3D plot, the ODE-steps sweep, and the
ground-truth fidelity measured against the synthetic truth.

    python -m pipelines.benchmark --out runs/benchmark --publish pipelines/results

Every number lands in results.json with the machine, device, torch version, configs and
git commit. Resumable: finished trainings are kept.

This module runs the steps in order (``run_benchmark``, ``extend_benchmark``); ``cli``
is the command line and ``render`` writes the report from results.json alone."""

from __future__ import annotations

import json
import time
from pathlib import Path

import click

from diff_model.config import from_dict
from mmflow_data.errors import UserError

from ..measure import machine_info, output_scale
from .data import make_benchmark_data
from .extend import (
    changed_pairs,
    earlier_left_out,
    merged_extensions,
    merged_results,
    merged_sections,
    require_same_data,
    without_pairs,
)
from .milliflow_section import milliflow_section
from .plan import PLAN, SEED_RUN, BenchmarkPlan, training_plan, variant_plan
from .probes import end_time_curves, rigid_track_curve, spread_study, window_curve
from .render import write_benchmark_report
from .score import evaluate_all, evaluate_new, paired_scores, segmentation_scores, steps_sweep, temporal_models
from .train import base_config, curve_summaries, logged_training_seconds, run_curves, run_time, train_variants


def run_benchmark(
    out: Path, plan: BenchmarkPlan = PLAN, publish: Path | None = None, progress: bool = True, changes_note: str = ""
) -> Path:
    """Every step of the benchmark into ``out`` (resumable); returns the report's path.
    ``changes_note``: what changed since the previously published report, a Markdown
    paragraph kept in results.json and printed in the report ('': none)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shards, t0 = out / "shards", time.perf_counter()
    data = make_benchmark_data(out, plan, progress)
    base = base_config(plan)
    runs = training_plan(plan.variants, plan.diff_seeds, plan.seed)
    trained, configs, train_logs = train_variants(out, shards, base, runs, progress, plan.jobs)
    curves = run_curves(out, runs)
    click.echo("[benchmark] evaluate every method on the test split")
    results, oracle_name, rows = evaluate_all(trained, shards, progress)
    click.echo("[benchmark] ODE-steps sweep")
    model, cfg, _ = trained["DiFF"]
    sweep = steps_sweep(model, cfg, shards, plan.sweep_steps, plan.sweep_samples)
    click.echo("[benchmark] the part track's window on the validation subjects")
    temporal = any(c.get("method") == "diff-t" for c in configs.values())
    windows = window_curve(shards, "val") if temporal else None
    rigid = rigid_track_curve(shards, "val") if temporal else None
    end_times = end_time_curves(temporal_models(trained), shards)
    click.echo("[benchmark] DiFF's spread over several starts")
    spread = spread_study(model, cfg, shards)
    milliflow = milliflow_section(out, shards, plan.epochs, plan.seed, progress) if plan.with_milliflow else None
    command = plan.command(base.epochs, [n for n in runs if not n.startswith(SEED_RUN)])
    results_json = {
        "machine": machine_info(),
        **run_time(out, time.perf_counter() - t0),
        **data,
        "configs": configs,
        "train": train_logs,
        "ode_steps": sweep,
        **curve_summaries(curves),
        "flot_output_scale": output_scale(out / "runs" / "flot", shards, "test") if "flot" in runs else None,
        "milliflow": milliflow,
        **paired_scores({name: r["per_sample"] for name, r in results.items()}),
        "oracle_name": oracle_name,
        "rows": rows,
        "segmentation": segmentation_scores(trained, shards),
        "spread": spread,
        "track_windows": windows,
        "rigid_track": rigid,
        "ode_end_times": end_times,
        "command": command,
        "base_config": base.to_dict(),
        **({"changes_note": changes_note} if changes_note else {}),
    }
    return write_benchmark_report(out, command, base, results, oracle_name, results_json, publish)


def extend_benchmark(
    out: Path,
    plan: BenchmarkPlan,
    published_path: Path,
    publish: Path | None = None,
    progress: bool = True,
    changes_note: str = "",
) -> Path:
    """The published benchmark at ``published_path`` with ``plan.variants`` trained into
    ``out`` (resumable) and added on the same data and test pairs (``extend``); returns
    the report's path."""
    out, t0 = Path(out), time.perf_counter()
    published = read_published(published_path)
    out.mkdir(parents=True, exist_ok=True)
    data = make_benchmark_data(out, plan, progress, fidelity=False)
    require_same_data(published, data, str(published_path))
    runs = variant_plan(plan.variants)
    trained, configs, train_logs = train_variants(out, out / "shards", base_config(plan), runs, progress, plan.jobs)
    end_times = end_time_curves(temporal_models(trained), out / "shards")
    click.echo("[benchmark] evaluate the new rows and the untrained baselines on the test split")
    new, new_rows = evaluate_new(trained, out / "shards", progress)
    new = without_pairs(new, earlier_left_out(published, {n: r["per_sample"] for n, r in new.items()}))
    changed = changed_pairs(published, {n: r["per_sample"] for n, r in new.items()}, str(published_path))
    merged = without_pairs(merged_results(published, new), changed)
    curves = curve_summaries(run_curves(out, runs))
    temporal = any(c.get("method") == "diff-t" for c in configs.values())
    now = time.perf_counter() - t0
    seconds = now + max(
        0.0, logged_training_seconds(out) - sum(t.get("train_seconds", 0.0) for t in train_logs.values())
    )
    entry = {
        "command": plan.command(plan.epochs, list(runs)) + f" --extend {published_path}",
        "machine": machine_info(),
        "seconds": seconds,
        "variants": list(runs) or sorted(set(new) - set(published["methods"])),
        "left_out_pairs": [published["per_pair"]["pairs"][i] for i in changed],
    }
    res = {
        **published,
        **paired_scores({name: r["per_sample"] for name, r in merged.items()}),
        "configs": merged_sections(published["configs"], configs),
        "train": merged_sections(published.get("train"), train_logs),
        "learning_curves": merged_sections(published["learning_curves"], curves["learning_curves"]),
        "curve_intervals": merged_sections(published.get("curve_intervals"), curves["curve_intervals"]),
        "rows": merged_sections(published.get("rows"), new_rows),
        "segmentation": merged_sections(published.get("segmentation"), segmentation_scores(trained, out / "shards")),
        "track_windows": window_curve(out / "shards", "val") if temporal else published.get("track_windows"),
        "rigid_track": rigid_track_curve(out / "shards", "val") if temporal else published.get("rigid_track"),
        "ode_end_times": merged_sections(published.get("ode_end_times"), end_times),
        "extensions": merged_extensions(published, entry),
        "seconds_total": published["seconds_total"] + seconds,
        "invocations": published["invocations"] + 1,
        **({"changes_note": changes_note} if changes_note else {}),
    }
    base = from_dict(published["base_config"])
    return write_benchmark_report(out, published["command"], base, merged, published["oracle_name"], res, publish)


def read_published(path: Path) -> dict:
    """A published benchmark's results.json; a UserError naming the file when it is not one."""
    try:
        res = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: cannot read it as a benchmark's results.json ({e})") from e
    missing = [k for k in ("dataset", "per_pair", "methods", "configs", "base_config", "command") if k not in res]
    if missing:
        raise UserError(f"{path}: not a benchmark's results.json (it lacks {', '.join(missing)})")
    return res
