"""Each trained temporal run's flow network against its own track start on one split: how much
of the start's error its correction removes, how large it is and which way it points, pooled
over every pair's points (``diff_model.evaluation.correction``), beside the EPE3D of both.

    python -m pipelines.correction --shards runs/benchmark/shards --run 'centred 16=runs/benchmark/runs/RUN' \\
        --out runs/correction --publish pipelines/results/correction
"""

from __future__ import annotations

import shlex
import time
from pathlib import Path

import click
import numpy as np
from tqdm import tqdm

from diff_model.evaluation.correction import CORRECTION_SUMS, correction_summary, correction_sums
from diff_model.evaluation.evaluate import eval_samples
from diff_model.evaluation.metrics import scene_flow_metrics
from diff_model.predict.predictors import TemporalPredictor
from mmflow_data.errors import GuardedCommand, UserError
from mmflow_data.files import refuse_overlap
from pipelines.measure import machine_info
from pipelines.report_blocks import write_results
from pipelines.tracks.run import trained_runs

from .render import write_correction_report


def run_correction(model, cfg, shards: Path, split: str, progress: bool = False) -> dict:
    """One run's start (t = 0) and end (its config's end time) on every pair of ``split``
    (each cloud cut as ``evaluate`` cuts it), pooled: ``correction_summary`` with the start's
    and the end's EPE3D (mean over pairs of each pair's mean, mm) and the pairs scored."""
    start, end = TemporalPredictor(model, cfg, steps=0), TemporalPredictor(model, cfg)
    samples, _ = eval_samples({"start": start}, shards, split, None, False)
    sums = dict.fromkeys(CORRECTION_SUMS, 0.0)
    epe_start, epe_end = [], []
    for s in tqdm(samples, desc=cfg.name, disable=not progress, leave=False):
        valid = np.asarray(s["flow_valid"], bool)
        if not valid.any():
            continue
        s0, s1 = start.predict(s)[valid], end.predict(s)[valid]
        flow, xyz = np.asarray(s["flow"])[valid], np.asarray(s["pc1"])[valid]
        for k, v in correction_sums(s0, s1, flow, xyz).items():
            sums[k] += v
        epe_start.append(scene_flow_metrics(s0, flow)["epe3d_mm"])
        epe_end.append(scene_flow_metrics(s1, flow)["epe3d_mm"])
    return {
        **correction_summary(sums),
        "pairs": len(epe_start),
        "end_time": cfg.ode_end_time,
        "epe3d_start_mm": float(np.mean(epe_start)),
        "epe3d_end_mm": float(np.mean(epe_end)),
    }


@click.command(cls=GuardedCommand)
@click.option("--shards", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True)
@click.option(
    "--run",
    "runs",
    multiple=True,
    required=True,
    metavar="NAME=RUN",
    help="A temporal model trained on SHARDS (diff-model train --out RUN). Repeatable.",
)
@click.option("--split", type=click.Choice(["val", "test"]), default="val", show_default=True)
@click.option("--out", type=click.Path(path_type=Path), default=Path("runs/correction"), show_default=True)
@click.option("--publish", type=click.Path(path_type=Path), default=None, help="Copy results.json and report.md here.")
@click.option("--overwrite", is_flag=True, help="Replace OUT's results.json and report.md.")
@click.option("--quiet", is_flag=True, help="No progress bars.")
def main(shards: Path, runs, split: str, out: Path, publish: Path | None, overwrite: bool, quiet: bool) -> None:
    """What each trained temporal run's flow network does to its own track start on SPLIT:
    the share of the start's error its correction removes, its size and its best scale, split
    about the line of sight."""
    inputs = [shards, *(Path(r.partition("=")[2]) for r in runs)]
    for target in (out, publish):
        if target is not None:
            refuse_overlap(target, inputs)
    if (out / "results.json").exists() and not overwrite:
        raise UserError(f"{out / 'results.json'}: exists; pass --overwrite to replace it")
    models = trained_runs(runs)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res = {
        "correction_of": {"shards": str(shards), "split": split},
        "command": f"python -m pipelines.correction --shards {shlex.quote(str(shards))} --split {split}"
        + "".join(f" --run {shlex.quote(r)}" for r in runs),
        "machine": machine_info(),
        "corrections": {},
    }
    for name, (model, cfg) in models.items():
        click.echo(f"[correction] {name}")
        res["corrections"][name] = run_correction(model, cfg, shards, split, progress=not quiet)
    res["seconds"] = time.perf_counter() - t0
    click.echo(f"report: {write_results(out, res, write_correction_report, publish)}")
