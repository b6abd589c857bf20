"""The hand-built part tracks on the benchmark's synthetic root, on the annotation's own
labels and without training: each window length (``probes.window_curve``) and each
part's rotation from the Doppler (``probes.rigid_track_curve``), on the benchmark's
validation subjects, beside a perfect per-part translation.

    python -m pipelines.tracks --out runs/tracks --publish pipelines/results/tracks
"""

from __future__ import annotations

import shlex
import time
from pathlib import Path

import click

from diff_model.training.checkpoint import CHECKPOINT, model_from_checkpoint
from mmflow_data.cli import FLOW_OPTION, LABELS_OPTION
from mmflow_data.errors import GuardedCommand, UserError
from pipelines.benchmark.cli import root_options
from pipelines.benchmark.data import make_benchmark_data
from pipelines.benchmark.plan import BenchmarkPlan
from pipelines.benchmark.probes import end_time_summary, rigid_track_curve, scored_end_times, twin_ratios, window_curve
from pipelines.measure import machine_info
from pipelines.report_blocks import write_results

from .render import write_tracks_report


def trained_runs(runs) -> dict:
    """name -> (model, config) of each NAME=RUN; a UserError naming the argument that is not one."""
    out = {}
    for arg in runs:
        name, sep, folder = arg.partition("=")
        if not sep or not name or not folder:
            raise UserError(f"--run {arg!r}: expected NAME=RUN (a run folder of diff-model train)")
        model, cfg = model_from_checkpoint(Path(folder) / CHECKPOINT)
        if cfg.method != "diff-t":
            raise UserError(f"--run {arg!r}: {folder} holds a {cfg.method} model, not a temporal DiFF (diff-t)")
        out[name] = (model, cfg)
    return out


def twin_pairs(twins, runs: dict) -> dict[str, str]:
    """run -> twin of each RUN=TWIN, both names of ``runs``; a UserError naming the argument that is not."""
    out = {}
    for arg in twins:
        run, sep, twin = arg.partition("=")
        if not sep or run not in runs or twin not in runs or run == twin:
            raise UserError(f"--twin {arg!r}: expected RUN=TWIN, two names of the --run arguments ({', '.join(runs)})")
        out[run] = twin
    return out


@click.command(cls=GuardedCommand)
@click.option("--out", type=click.Path(path_type=Path), default=Path("runs/tracks"), show_default=True)
@click.option("--publish", type=click.Path(path_type=Path), default=None, help="Copy results.json and report.md here.")
@click.option("--split", type=click.Choice(["val", "test"]), default="val", show_default=True)
@FLOW_OPTION
@LABELS_OPTION
@root_options
@click.option(
    "--run",
    "runs",
    multiple=True,
    metavar="NAME=RUN",
    help="A temporal model trained on OUT/shards (diff-model train --out RUN): its sampler stopped at each end time "
    "(0: its track start alone) on the same split. Repeatable.",
)
@click.option(
    "--twin",
    "twins",
    multiple=True,
    metavar="RUN=TWIN",
    help="Two --run names: RUN's start and end over TWIN's on the same pairs, with paired intervals (a run and the "
    "one it differs from by one setting). Repeatable.",
)
@click.option("--quiet", is_flag=True, help="No progress bars.")
def main(
    out: Path, publish: Path | None, split: str, flow_rule: str, label_rule: str, runs, twins, quiet: bool, **root
) -> None:
    """Score the hand-built part tracks (window lengths, each part's rotation from the
    Doppler) on the annotation's own labels, on the benchmark's root (its options;
    synthesised and prepared once into OUT); with --run, trained models' starts and end
    times too."""
    plan = BenchmarkPlan(**root, flow_rule=flow_rule, label_rule=label_rule)
    t0 = time.perf_counter()
    models = trained_runs(runs)  # a bad --run or --twin is refused before the root is made
    pairs = twin_pairs(twins, models)
    make_benchmark_data(out, plan, progress=not quiet, fidelity=False)
    click.echo(f"[tracks] the part tracks on the {split} split")
    res = {
        "tracks_of": {"root": root, "split": split, "flow_rule": flow_rule, "label_rule": label_rule},
        "command": f"python -m pipelines.tracks --split {split} --flow {flow_rule} --labels {label_rule} "
        + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in root.items()),
        "machine": machine_info(),
        "track_windows": window_curve(out / "shards", split),
        "rigid_track": rigid_track_curve(out / "shards", split),
    }
    if runs:
        click.echo(f"[tracks] {len(runs)} trained runs at each end time")
        scored = scored_end_times(models, out / "shards", split)
        res["run_end_times"] = end_time_summary(scored, split)
        res["command"] += "".join(f" --run {shlex.quote(r)}" for r in runs)
        if pairs:
            res["run_twins"] = twin_ratios(scored, pairs)
            res["command"] += "".join(f" --twin {shlex.quote(t)}" for t in twins)
    res["seconds"] = time.perf_counter() - t0
    click.echo(f"report: {write_results(out, res, write_tracks_report, publish)}")
