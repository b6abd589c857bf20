"""The demo, the README's main job: synthetic mmBody -> ground truth -> shards -> DiFF
training (the 'cpu' config) -> evaluation against baselines -> report.md with plots.

    python -m pipelines.demo --out runs/demo
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import click

from diff_model.config import RunOptions, from_dict, load_config
from diff_model.evaluation.intervals import curve_intervals, method_intervals, per_pair_columns, per_subject_table
from diff_model.evaluation.metrics import table_ii
from diff_model.predict.spread import spread_radius
from mmflow_data.errors import GuardedCommand, UserError
from mmflow_data.files import atomic_write
from mmflow_data.inspection import format_part_table, part_table, plot_frame, view_raw_pair
from mmflow_data.markdown import table
from mmflow_data.mmbody import MmBodyRoot
from mmflow_data.predictions import write_predictions
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.synth import SynthConfig, synthesize
from mmflow_data.synth.write import TEST_SCENE, VAL_SCENE, validation_splits
from mmflow_data.view import write_view

from .report_blocks import (
    against_prior,
    ci,
    cumulative_epe_plot,
    curve_rows,
    interval_rows,
    machine_info,
    per_subject_rows,
    prediction_plot,
    results_from_columns,
    verdict,
    write_json,
)

#: The demo's data and training: many short train subjects, since the model study found
#: DiFF's gain over its prior to grow with the number of training pairs, and frames of one
#: subject cost the same as frames of a new one (pipelines/results/study.md); test subjects
#: long enough to score on; epochs that fit about 5 minutes on 2 cores in all.
DEMO_TRAIN_SUBJECTS = 400
DEMO_TRAIN_FRAMES = 5
DEMO_TEST_FRAMES = 30
#: Unseen test subjects (and as many validation subjects).
DEMO_TEST_SUBJECTS = 4
DEMO_EPOCHS = 6
#: Validation pairs scored after every epoch (evenly spaced).
DEMO_VAL_PAIRS = 60
#: The measured choice of the demo's model (``python -m pipelines.demo_choice``), quoted by
#: the report of a demo with the data plan it was measured on.
DEMO_CHOICE = Path(__file__).parent / "results" / "demo_choice.json"
#: The plan fields a candidate of that choice sets; the rest is the data and schedule they share.
CHOICE_FIELDS = ("config", "epochs")
#: What the demo calls each trainable method in its steps and its report.
MODEL_LABELS = {"diff": "DiFF", "diff-t": "DiFF-T", "flot": "FLOT"}
#: Noisy starts behind the prediction plot's spread panel (one pair: a fraction of a second).
PLOT_STARTS = 8


@dataclass(frozen=True)
class DemoPlan:
    """What the demo synthesises and trains: ``train_sequences`` subjects of ``frames``
    frames, ``test_sequences`` unseen subjects of ``test_frames`` frames in each test scene
    (and as many validation subjects in the validation scene, ``VAL_SCENE``, the one
    convention of every recipe: the learning curve, and so how far the demo's training is
    from its plateau, is measured on them), trained for ``epochs`` with the named
    ``config``; ``seed`` seeds the data and the training."""

    train_sequences: int = DEMO_TRAIN_SUBJECTS
    test_scenes: tuple[str, ...] = (TEST_SCENE,)
    test_sequences: int = DEMO_TEST_SUBJECTS
    frames: int = DEMO_TRAIN_FRAMES
    test_frames: int | None = DEMO_TEST_FRAMES
    epochs: int = DEMO_EPOCHS
    config: str = "cpu"
    seed: int = 0

    def __post_init__(self):
        if VAL_SCENE in self.test_scenes:
            raise UserError(f"--test-scenes {','.join(self.test_scenes)}: {VAL_SCENE} holds the validation subjects")

    def synth_config(self) -> SynthConfig:
        return SynthConfig(
            train_sequences=self.train_sequences,
            test_scenes=(*self.test_scenes, VAL_SCENE),
            test_sequences=self.test_sequences,
            frames=self.frames,
            test_frames=self.test_frames,
            seed=self.seed,
        )


PLAN = DemoPlan()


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


def measured_choice(plan: DemoPlan) -> dict | None:
    """The committed choice of the demo's model (DEMO_CHOICE), where it was measured on
    this plan's data (every field but CHOICE_FIELDS, which the candidates set)."""
    if not DEMO_CHOICE.exists():
        return None
    choice = json.loads(DEMO_CHOICE.read_text())
    shared = {k: v for k, v in json.loads(json.dumps(asdict(plan))).items() if k not in CHOICE_FIELDS}
    same = choice.get("plan") == shared
    return choice if same else None


def choice_rows(choice: dict | None) -> list[str]:
    """The report's section on which model the demo trains and why, where it was measured."""
    if not choice:
        return []
    chosen = choice["chosen"]
    head = ["config", "epochs", "model", "whole demo (s)", "EPE3D (mm)", "÷ prior [95 %]", "÷ first [paired 95 %]"]
    body = [
        [
            f"`{r['config']}`",
            r["epochs"],
            r["model"],
            f"{r['seconds']:.0f}",
            f"{r['epe3d_mm']:.2f}",
            ci(r["ratio_to_prior"]),
            ci(r["against_first"]) if "against_first" in r else "–",
        ]
        for r in choice["rows"]
    ]
    return [
        "## Which model the demo trains",
        "",
        f"Measured on this demo's data and its test pairs (`{choice['command']}`, commit "
        f"{choice['machine']['git_commit']}): the demo trains `--config {chosen['config']} --epochs "
        f"{chosen['epochs']}` because {choice['why']}. A "
        f"candidate replaces the two-frame DiFF only if its whole demo fits {choice['budget_s']:.0f} s on 2 cores "
        "and its paired interval against it is below 1.",
        "",
        *table(head, body),
        "",
    ]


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
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.training.loop import train

    return train(shards, cfg, run, RunOptions(progress=progress), overwrite=True)


def evaluate_run(shards: Path, run: Path, progress: bool):
    """The trained model (DiFF or DiFF-T) from the measured Doppler prior and the untrained
    baselines on the test split: the model's name, the predictors, their results."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.data.pairs import data_frame_rate
    from diff_model.evaluation.evaluate import evaluate
    from diff_model.predict.baselines import UNTRAINED
    from diff_model.predict.methods import predictor_for
    from diff_model.training.checkpoint import model_from_checkpoint

    model, cfg = model_from_checkpoint(run / "checkpoint.pt")
    trained = predictor_for(model, cfg, prior="doppler", fps_hz=data_frame_rate(shards))
    preds = {trained.name: trained, **{name: cls() for name, cls in UNTRAINED.items()}}
    return trained.name, preds, evaluate(preds, shards, "test", progress=progress)


def plot_one_prediction(shards: Path, preds: dict, name: str, out_png: Path) -> Path:
    """The trained model ``preds[name]`` and the Doppler prior against the ground truth on
    the middle test pair, with DiFF's spread over PLOT_STARTS noisy starts (DiFF-T samples
    one start: no spread panel)."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.data.pairs import open_split
    from diff_model.predict.predictors import DiFFPredictor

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
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.predict.stream import pairs_to_predict, predict_pairs, prediction_info

    files, pairs = predict_pairs(diff, pairs_to_predict(shards, "test", None), progress=False)
    info = prediction_info(diff, diff.cfg, ckpt, "test", shards)
    path = write_predictions(out / "predictions.h5", info, files, pairs)
    first = sorted(files)[0]
    data = write_view(shards / first, out / "view.html", predictions=path)
    return {"predictions": path.name, "view": "view.html", "view_sequence": data["sequence"]}


def render_demo_report(out: Path, results: dict | None = None) -> Path:
    """report.md and its cumulative plot from ``out/results.json`` (or its content
    ``results``) and the figures it names: nothing is trained, predicted or scored."""
    res = results if results is not None else json.loads((Path(out) / "results.json").read_text())
    demo, plan, info = res["demo"], DemoPlan(**res["demo"]["plan"]), res["machine"]
    scfg, cfg, last, aggregates = plan.synth_config(), from_dict(res["config"]), res["train"], res["methods"]
    name = demo.get("model", "DiFF")
    intervals, curve = res["intervals"], res["curve_intervals"][name]
    cum_png = cumulative_epe_plot(
        results_from_columns(res), Path(out) / "cumulative_epe.png", "Cumulative per-sample EPE3D (test split)"
    )
    seq, k = demo["inspected"]["sequence"], demo["inspected"]["k"]
    md = [
        "# mmflow demo report",
        "",
        f"Synthetic mmBody: {scfg.train_sequences} train subjects with {scfg.frames} frames each, "
        f"{scfg.test_sequences} unseen test subject(s) with {scfg.test_frames or scfg.frames} frames each in each of "
        f"the test scenes {', '.join(plan.test_scenes)} (as many validation subjects in {VAL_SCENE}); "
        f"{res['prepare']['splits']} samples per split. Trained with "
        f"the `{cfg.name}` config for "
        f"{last.get('epoch')} epochs (final loss {last.get('loss', float('nan')):.3e}). {name} starts from the "
        "measured Doppler prior at test time (no ground-truth information). Times are CPU milliseconds per sample on "
        f"{info['device']}, {info['processor']}.",
        "",
        table_ii(aggregates, "Table II layout, test split"),
        "",
        verdict(aggregates, name) + " " + against_prior(aggregates, name, intervals=intervals),
        "",
        *choice_rows(res.get("model_choice")),
        f"With {intervals['subjects']} test subjects these intervals are wide: the benchmark's 16 subjects "
        "(`pipelines/results/report.md`) pin the ratio down far better.",
        "",
        *interval_rows(intervals),
        "",
        *per_subject_rows(res["per_subject"]),
        "",
        "## How far from the plateau",
        "",
        *curve_rows(name, curve),
        "",
        "## Cumulative EPE3D",
        "",
        f"![cumulative EPE3D]({cum_png.name})",
        "",
        f"## Per-part transforms of {seq}, pair ({k}, {k + 1})",
        "",
        f"![per-part transforms]({demo['figures']['parts']})",
        "",
        "```",
        demo["part_table"],
        "```",
        "",
        "## Prediction against ground truth (one test pair)",
        "",
        f"![prediction]({demo['figures']['prediction']})",
        "",
        *view_rows(demo["figures"], name),
        f"Total time {demo['seconds']:.0f} s. Machine: {info['machine']}, torch {info['torch']}, "
        f"commit {info['git_commit']}.",
    ]
    return atomic_write(Path(out) / "report.md", "\n".join(md) + "\n")


def view_rows(figures: dict, name: str = "DiFF") -> list[str]:
    """The report's lines on the interactive page, where the run wrote one."""
    if "view" not in figures:
        return []
    return [
        "## The whole test sequence, interactive",
        "",
        f"[{figures['view']}]({figures['view']}) is `mmflow view` of {figures['view_sequence']}: open it in any "
        "browser, offline. Step or play the frames, turn the cloud, switch parts and the arrows of the ground truth, "
        f"the Doppler prior and {name}'s prediction on and off, colour by error. {name}'s flow for every test pair "
        f"is in [{figures['predictions']}]({figures['predictions']}), as `diff-model predict` writes it; "
        f"`diff-model eval --predictions {figures['predictions']}` scores it.",
        "",
    ]


if __name__ == "__main__":
    main()
