"""The demo, the README's main job: synthetic mmBody -> ground truth -> shards -> DiFF
training (the 'cpu' config) -> evaluation against baselines -> report.md with plots.

    python -m pipelines.demo --out runs/demo

This module computes everything into ``OUT/results.json``; ``render`` writes the report from it.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict
from pathlib import Path

import click

from diff_model.config import RunOptions, load_config
from diff_model.data.pairs import data_frame_rate, open_split
from diff_model.evaluation.evaluate import evaluate
from diff_model.evaluation.intervals import curve_intervals, method_intervals, per_pair_columns, per_subject_table
from diff_model.evaluation.metrics import table_ii
from diff_model.predict.baselines import UNTRAINED
from diff_model.predict.methods import predictor_for
from diff_model.predict.predictors import DiFFPredictor
from diff_model.predict.spread import spread_radius
from diff_model.predict.stream import pairs_to_predict, predict_pairs, prediction_info
from diff_model.training.checkpoint import model_from_checkpoint
from diff_model.training.loop import train
from mmflow_data.errors import GuardedCommand
from mmflow_data.files import atomic_write
from mmflow_data.inspection import format_part_table, part_table, plot_frame, view_raw_pair
from mmflow_data.mmbody import MmBodyRoot
from mmflow_data.predictions import write_predictions
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.synth import synthesize
from mmflow_data.synth.write import validation_splits
from mmflow_data.view import write_view

from ..measure import machine_info
from ..report_blocks import against_prior, prediction_plot, verdict, write_json
from .plan import DEMO_VAL_PAIRS, MODEL_LABELS, PLAN, PLOT_STARTS, DemoPlan, measured_choice
from .render import render_demo_report


@click.command(cls=GuardedCommand, context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    default=Path("runs/demo"),
    show_default=True,
    help="Everything is written under this folder.",
)
@click.option("--train-sequences", default=PLAN.train_sequences, show_default=True, help="Synthetic train subjects.")
@click.option("--test-scenes", default=",".join(PLAN.test_scenes), show_default=True, help="Test scenes.")
@click.option(
    "--test-sequences", default=PLAN.test_sequences, show_default=True, help="Unseen subjects per test scene."
)
@click.option("--frames", default=PLAN.frames, show_default=True, help="Frames per train subject.")
@click.option("--test-frames", default=PLAN.test_frames, show_default=True, help="Frames per test subject.")
@click.option("--epochs", default=PLAN.epochs, show_default=True, type=click.IntRange(min=1), help="Training epochs.")
@click.option(
    "--config", default=PLAN.config, show_default=True, help="Training config: cpu | tiny | paper | JSON file."
)
@click.option("--seed", default=PLAN.seed, show_default=True)
@click.option("--quiet", is_flag=True, help="No progress bars.")
def main(out: Path, test_scenes: str, quiet: bool, **plan):
    """Run the synthetic demo end to end and print where the report is."""
    plan = DemoPlan(test_scenes=tuple(s for s in test_scenes.split(",") if s), **plan)  # the other options by name
    report = run_demo(out, plan, progress=not quiet)
    click.echo(f"report: {report}")


def run_demo(out: Path, plan: DemoPlan = PLAN, progress: bool = True) -> Path:
    """Every step of the demo into ``out`` (which the demo owns: reruns replace it):
    compute everything into ``out/results.json``, then render the report from it alone;
    returns the report's path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    raw, shards, run = out / "raw", out / "shards", out / "run"
    scfg = plan.synth_config()
    click.echo("[demo] 1/6 synthesise a small mmBody root")
    syn, prep = make_data(raw, shards, scfg, progress)
    click.echo("[demo] 3/6 inspect one frame")
    frame = inspect_one_frame(raw, min(10, plan.frames - 2), out)
    cfg = load_config(plan.config, epochs=plan.epochs, seed=plan.seed, val_split="val", val_max_samples=DEMO_VAL_PAIRS)
    click.echo(f"[demo] 4/6 train {MODEL_LABELS[cfg.method]} ({plan.config} config)")
    last = train_fresh(shards, cfg, run, progress)
    click.echo(f"[demo] 5/6 evaluate {MODEL_LABELS[cfg.method]} and baselines on unseen subjects")
    name, preds, results = evaluate_run(shards, run, progress)
    pred_png = plot_one_prediction(shards, preds, name, out / "prediction.png")
    viewed = predict_and_view(shards, preds[name], run / "checkpoint.pt", out)
    click.echo("[demo] 6/6 write the report")
    aggregates = {k: v["aggregate"] for k, v in results.items()}
    per_sample = {k: v["per_sample"] for k, v in results.items()}
    intervals = method_intervals(per_sample)
    log = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    write_json(
        out / "results.json",
        {
            "machine": machine_info(),
            "demo": {
                "plan": asdict(plan),
                "seconds": time.perf_counter() - t_start,
                "figures": {"parts": frame["png"], "prediction": pred_png.name, **viewed},
                "inspected": frame["pair"],
                "model": name,
                "part_table": frame["table"],
            },
            "config": cfg.to_dict(),
            "train": last,
            "methods": aggregates,
            "synth": syn,
            "prepare": {k: prep[k] for k in ("pairs_written", "splits")},
            "intervals": intervals,
            "per_subject": per_subject_table(per_sample),
            "curve_intervals": {name: curve_intervals(log)},
            "model_choice": measured_choice(plan),
            "per_pair": per_pair_columns(per_sample),
        },
    )
    report = render_demo_report(out)
    click.echo(table_ii(aggregates))
    click.echo(verdict(aggregates, name) + " " + against_prior(aggregates, name, intervals=intervals))
    return report


def make_data(raw: Path, shards: Path, scfg, progress: bool) -> tuple[dict, dict]:
    """Synthesise the raw root anew and prepare its shards from scratch."""
    syn = synthesize(raw, scfg, overwrite=True, progress=progress)
    click.echo("[demo] 2/6 prepare shards")
    shutil.rmtree(shards, ignore_errors=True)  # the raw data were regenerated
    split = atomic_write(raw.parent / "split.json", validation_splits(scfg))
    return syn, prepare(raw, shards, PrepareConfig(split=str(split)), progress=progress)


def inspect_one_frame(raw: Path, k: int, out: Path) -> dict:
    """The per-part plot (its file name) and table of pair (k, k+1) of the first sequence."""
    view = view_raw_pair(MmBodyRoot(raw).sequences[0], k)
    png = plot_frame(view, out / "part_transforms.png")
    return {
        "png": png.name,
        "table": format_part_table(part_table(view), "kinematic"),
        "pair": {"sequence": view.sequence, "k": view.k},
    }


def train_fresh(shards: Path, cfg, run: Path, progress: bool) -> dict:
    """Train from scratch into ``run`` (the demo's own folder)."""
    return train(shards, cfg, run, RunOptions(progress=progress), overwrite=True)


def evaluate_run(shards: Path, run: Path, progress: bool):
    """The trained model (DiFF or DiFF-T) from the measured Doppler prior and the untrained
    baselines on the test split: the model's name, the predictors, their results."""
    model, cfg = model_from_checkpoint(run / "checkpoint.pt")
    trained = predictor_for(model, cfg, prior="doppler", fps_hz=data_frame_rate(shards))
    preds = {trained.name: trained, **{name: cls() for name, cls in UNTRAINED.items()}}
    return trained.name, preds, evaluate(preds, shards, "test", progress=progress)


def plot_one_prediction(shards: Path, preds: dict, name: str, out_png: Path) -> Path:
    """The trained model ``preds[name]`` and the Doppler prior against the ground truth on
    the middle test pair, with DiFF's spread over PLOT_STARTS noisy starts (DiFF-T samples
    one start: no spread panel)."""
    trained = preds[name]
    test = open_split(shards, "test", window_offsets=getattr(trained, "window_offsets", ()))
    sample = test[len(test) // 2]
    spread = None
    if isinstance(trained, DiFFPredictor):
        sampled = DiFFPredictor(trained.model, trained.cfg, "doppler", samples=PLOT_STARTS)
        spread = (f"{name} over {PLOT_STARTS} noisy starts", spread_radius(sampled.predict_spread(sample)[1]))
    shown = {n: p.predict(sample) for n, p in preds.items() if n in (name, "doppler")}
    return prediction_plot(sample, shown, out_png, spread=spread)


def predict_and_view(shards: Path, diff, ckpt: Path, out: Path) -> dict:
    """DiFF's flow for every test pair into ``out/predictions.h5`` (as ``diff-model
    predict`` writes it), and ``out/view.html`` of the first test sequence with it."""
    files, pairs = predict_pairs(diff, pairs_to_predict(shards, "test", None), progress=False)
    info = prediction_info(diff, diff.cfg, ckpt, "test", shards)
    path = write_predictions(out / "predictions.h5", info, files, pairs)
    first = sorted(files)[0]
    data = write_view(shards / first, out / "view.html", predictions=path)
    return {"predictions": path.name, "view": "view.html", "view_sequence": data["sequence"]}


if __name__ == "__main__":
    main()
