"""Does a model trained on the better ground truth get closer to the body's true motion?
The DiFF of two benchmark runs that differ only in the ground truth's rules, each scored
on its own test shards (the same returns, the same truth) against the annotation and
against the synthetic truth, with paired 95 % intervals over the test subjects.

    python -m pipelines.benchmark --out runs/gt_surface ...
    python -m pipelines.benchmark --out runs/gt_paper ... --flow rigid --labels bone
    python -m pipelines.fidelity.trained runs/gt_surface runs/gt_paper --publish pipelines/results/fidelity/trained
"""

from __future__ import annotations

import json
from pathlib import Path

import click
import numpy as np

from diff_model.evaluation.evaluate import evaluate
from diff_model.evaluation.intervals import check_same_pairs, paired_ratio_interval
from diff_model.evaluation.metrics import VS_TRUTH
from diff_model.predict.baselines import DopplerPrior
from diff_model.predict.methods import predictor_for
from diff_model.training.checkpoint import model_from_checkpoint
from mmflow_data.errors import GuardedCommand, UserError
from mmflow_data.files import atomic_write
from mmflow_data.shards import ShardDataset
from pipelines.measure import machine_info

from .render_trained import write_trained_report


def rules_of(shards: Path) -> str:
    """The ground truth's rules of a shard folder, in words."""
    a = ShardDataset(shards).attrs()
    return f"flow {a.flow_rule}, labels {a.label_rule or 'bone'}"


def score_run(out: Path, progress: bool) -> dict:
    """The run's DiFF and the measured Doppler prior on its test split, per pair against
    the annotation and the truth."""
    ckpt = out / "runs" / "DiFF" / "checkpoint.pt"
    if not ckpt.is_file():
        raise UserError(f"{out}: no trained DiFF ({ckpt}); run the benchmark there first")
    model, cfg = model_from_checkpoint(ckpt)
    got = evaluate({"DiFF": predictor_for(model, cfg), "doppler": DopplerPrior()}, out / "shards", "test", progress)
    return {"rules": rules_of(out / "shards"), "per_sample": {n: r["per_sample"] for n, r in got.items()}}


def compare(a: dict, b: dict) -> dict:
    """Both runs' means and the paired ratios of run a's DiFF to run b's, against the annotation and the truth."""
    pairs = check_same_pairs({"a": a["per_sample"]["DiFF"], "b": b["per_sample"]["DiFF"]})
    subjects = [s for s, _ in pairs]

    def column(run, name, metric):
        return np.array([r[metric] for r in run["per_sample"][name]], np.float64)

    out = {"pairs": len(pairs), "subjects": len(set(subjects)), "runs": {}}
    for key, run in (("a", a), ("b", b)):
        out["runs"][key] = {"rules": run["rules"]}
        for against, metric in (("annotation", "epe3d_mm"), ("truth", "epe3d_mm" + VS_TRUTH)):
            model, prior = column(run, "DiFF", metric), column(run, "doppler", metric)
            out["runs"][key][against] = {
                "diff_epe3d_mm": float(model.mean()),
                "prior_epe3d_mm": float(prior.mean()),
                "ratio_to_prior": float(model.mean() / prior.mean()),
                "ratio_ci95": paired_ratio_interval(model, prior, subjects),
            }
    truth = "epe3d_mm" + VS_TRUTH
    va, vb = column(a, "DiFF", truth), column(b, "DiFF", truth)
    out["a_over_b_vs_truth"] = {"value": float(va.mean() / vb.mean()), "ci95": paired_ratio_interval(va, vb, subjects)}
    return out


@click.command(cls=GuardedCommand)
@click.argument("run_a", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("run_b", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--publish", type=click.Path(path_type=Path), default=None, help="Write results.json and report.md here.")
@click.option("--quiet", is_flag=True, help="No progress bars.")
def main(run_a: Path, run_b: Path, publish: Path | None, quiet: bool) -> None:
    """Score the DiFF of benchmark runs RUN_A and RUN_B (two ground truths) against the truth on the same pairs."""
    a, b = score_run(run_a, not quiet), score_run(run_b, not quiet)
    res = {
        "trained_on": {"a": str(run_a), "b": str(run_b)},
        "commands": [json.loads((r / "results.json").read_text())["command"] for r in (run_a, run_b)],
        "machine": machine_info(),
        **compare(a, b),
    }
    out = publish or run_a
    atomic_write(Path(out) / "results.json", res)
    click.echo(f"report: {write_trained_report(Path(out), res)}")


if __name__ == "__main__":
    main()
