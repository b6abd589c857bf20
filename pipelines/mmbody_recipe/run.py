"""The paper recipe on a real mmBody download: RAW_ROOT -> prepare --split paper ->
training with the 'paper' config -> evaluation on the test split -> report. Every step
resumes after an interruption (complete shards are kept, training continues from its
last epoch checkpoint, a finished training is not redone).

    python -m pipelines.mmbody_recipe /data/mmBody --out runs/mmbody
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import click

from diff_model.config import RunOptions, load_config
from diff_model.evaluation.evaluate import evaluate, write_report
from diff_model.evaluation.intervals import method_intervals, per_pair_columns, per_subject_table
from diff_model.predict.baselines import UNTRAINED
from diff_model.predict.predictors import DiFFPredictor
from diff_model.training.checkpoint import CHECKPOINT, model_from_checkpoint
from diff_model.training.distributed import resolve_device
from diff_model.training.loop import train_unless_finished
from mmflow_data.cli import FLOW_OPTION, LABELS_OPTION
from mmflow_data.errors import GuardedCommand
from mmflow_data.prepare import prepare

from ..measure import machine_info
from ..report_blocks import write_json
from .plan import PLAN, MmBodyPlan
from .render import render_mmbody_report


@click.command(cls=GuardedCommand, context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("raw_root", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), default=Path("runs/mmbody"), show_default=True)
@click.option(
    "--config", default=PLAN.config, show_default=True, help="Training config: paper | cpu | tiny | JSON file."
)
@click.option("--split", default=PLAN.split, show_default=True, help="Shard split: paper | all | JSON file.")
@click.option("--epochs", type=int, default=PLAN.epochs, help="Override the config's epochs.")
@click.option("--workers", default=PLAN.workers, show_default=True, help="Parallel prepare workers.")
@click.option("--fps", default=PLAN.fps, show_default=True, help="C of the measured Doppler prior.")
@click.option(
    "--doppler-sign",
    type=click.Choice(["1", "-1"]),
    default=f"{PLAN.doppler_sign:g}",
    show_default=True,
    help="sigma of the measured prior; check it first with 'mmflow doppler-check RAW_ROOT'.",
)
@click.option("--steps", default=PLAN.steps, show_default=True, help="ODE steps at evaluation.")
@click.option("--device", default=PLAN.device, show_default=True, help="auto (CUDA when available), cpu, cuda:N.")
@FLOW_OPTION
@LABELS_OPTION
@click.option(
    "--body-model",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="The SMPL-X model file the meshes were fitted with: the surface rules cast rays at its triangles.",
)
@click.option("--quiet", is_flag=True)
def main(raw_root, out, doppler_sign, quiet, **plan):
    """Run the paper's mmBody protocol on RAW_ROOT (resumable)."""
    plan = MmBodyPlan(doppler_sign=float(doppler_sign), **plan)  # the other options by name
    click.echo(f"report: {run_mmbody(raw_root, out, plan, progress=not quiet)}")


def run_mmbody(raw_root: Path, out: Path, plan: MmBodyPlan = PLAN, progress: bool = True) -> Path:
    """Prepare, train (unless finished) and evaluate into ``out``/results.json, then render
    the report from it alone; returns the report's path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shards, run = out / "shards", out / "run"
    click.echo("[mmbody] prepare shards (complete shards from an earlier run are kept)")
    prep = prepare(raw_root, shards, plan.prepare_config(), workers=plan.workers, progress=progress)
    cfg = load_config(plan.config, epochs=plan.epochs)
    ck = run / CHECKPOINT
    if (
        train_unless_finished(
            shards, cfg, run, f"train DiFF, '{cfg.name}' config", RunOptions(device=plan.device, progress=progress)
        )
        is None
    ):
        click.echo(f"[mmbody] training already finished ({ck})")
    click.echo("[mmbody] evaluate on the test split (measured Doppler prior)")
    dev = resolve_device(plan.device)
    model, cfg = model_from_checkpoint(ck, device=dev)
    preds = {"DiFF": DiFFPredictor(model, cfg, "doppler", plan.steps, dev), **{k: c() for k, c in UNTRAINED.items()}}
    results = evaluate(preds, shards, "test", progress=progress)
    write_report(results, out / "eval", title=f"mmBody test split, {plan.steps} steps")
    per_sample = {k: v["per_sample"] for k, v in results.items()}
    write_json(
        out / "results.json",
        {
            "machine": machine_info(),
            "mmbody": {"plan": asdict(plan), "raw_root": str(raw_root)},
            "config": cfg.to_dict(),
            "methods": {k: v["aggregate"] for k, v in results.items()},
            "prepare": {"splits": prep["splits"], "pairs_written": prep["pairs_written"]},
            "intervals": method_intervals(per_sample),
            "per_subject": per_subject_table(per_sample),
            "per_pair": per_pair_columns(per_sample),
        },
    )
    return render_mmbody_report(out)


if __name__ == "__main__":
    main()
