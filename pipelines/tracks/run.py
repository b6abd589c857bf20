"""The hand-built part tracks on the benchmark's synthetic root, on the annotation's own
labels and without training: each window length (``probes.window_curve``) and each
part's rotation from the Doppler (``probes.rigid_track_curve``), on the benchmark's
validation subjects, beside a perfect per-part translation.

    python -m pipelines.tracks --out runs/tracks --publish pipelines/results/tracks
"""

from __future__ import annotations

import time
from pathlib import Path

import click

from mmflow_data.cli import FLOW_OPTION, LABELS_OPTION
from mmflow_data.errors import GuardedCommand
from pipelines.benchmark.cli import root_options
from pipelines.benchmark.data import make_benchmark_data
from pipelines.benchmark.plan import BenchmarkPlan
from pipelines.benchmark.probes import rigid_track_curve, window_curve
from pipelines.measure import machine_info
from pipelines.report_blocks import write_results

from .render import write_tracks_report


@click.command(cls=GuardedCommand)
@click.option("--out", type=click.Path(path_type=Path), default=Path("runs/tracks"), show_default=True)
@click.option("--publish", type=click.Path(path_type=Path), default=None, help="Copy results.json and report.md here.")
@click.option("--split", type=click.Choice(["val", "test"]), default="val", show_default=True)
@FLOW_OPTION
@LABELS_OPTION
@root_options
@click.option("--quiet", is_flag=True, help="No progress bars.")
def main(out: Path, publish: Path | None, split: str, flow_rule: str, label_rule: str, quiet: bool, **root) -> None:
    """Score the hand-built part tracks (window lengths, each part's rotation from the
    Doppler) on the annotation's own labels, on the benchmark's root (its options;
    synthesised and prepared once into OUT)."""
    plan = BenchmarkPlan(**root, flow_rule=flow_rule, label_rule=label_rule)
    t0 = time.perf_counter()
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
    res["seconds"] = time.perf_counter() - t0
    click.echo(f"report: {write_results(out, res, write_tracks_report, publish)}")
