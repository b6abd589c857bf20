"""The reproduction harness: a fixed-seed synthetic mmBody, DiFF and its ablations, FLOT
and the untrained baselines trained and evaluated under one protocol; Table II- and
Table III-style tables, the cumulative EPE3D plot, the ODE-steps sweep, and the
ground-truth fidelity measured against the synthetic truth.

    python -m pipelines.benchmark --out runs/benchmark --publish pipelines/results

Every number lands in results.json with the machine, device, torch version, configs and
git commit. Resumable: finished trainings are kept.
"""

from __future__ import annotations

import json
import shlex
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path

import click

from diff_model.config import CAUSAL_WINDOW, CENTRED_WINDOW, RunOptions, from_dict, load_config, temporal_fields
from diff_model.evaluation.intervals import (
    curve_intervals,
    method_intervals,
    paired_against,
    per_pair_columns,
    per_subject_table,
)
from diff_model.evaluation.metrics import confidence_table, segmentation_accuracy, table_ii
from diff_model.training.stop_options import stop_rule_options
from mmflow_data.errors import GuardedCommand, UserError
from mmflow_data.files import atomic_write, real, refuse_overlap
from mmflow_data.milliflow import import_milliflow
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.stats import (
    MEDIAN_GOAL_TIMES_OFFSET,
    P95_BEFORE_MM,
    P95_GOAL_CUT,
    fidelity_decomposition,
    groundtruth_fidelity,
)
from mmflow_data.synth import SynthConfig, synthesize
from mmflow_data.synth.milliflow_fixture import write_fixture
from mmflow_data.synth.write import scene_splits

from .report_blocks import (
    against_prior,
    against_spread,
    cumulative_epe_plot,
    curve_rows,
    flat_window_words,
    interval_rows,
    log_axes,
    machine_info,
    output_scale,
    per_subject_rows,
    pyplot,
    results_from_columns,
    save_figure,
    scale_words,
    steps_plot,
    verdict,
    write_json,
)
from .track_windows import window_curve, window_rows
from .uncertainty import reliability_plot, spread_rows, spread_study

#: name -> (config overrides, test-time prior). DiFF variants share the base config.
VARIANTS = {
    "DiFF": ({}, "doppler"),
    # the paper's ablation: the network sees no Doppler at all (Gaussian start, xyz-only input)
    "DiFF w/o Doppler prior": (
        {"prior": "gaussian", "eval_prior": "gaussian", "model": {"use_features": False}},
        "gaussian",
    ),
    "DiFF with MLP": ({"model": {"activation": "mlp"}}, "doppler"),
    "DiFF static conditioning": ({"model": {"conditioning": "static"}}, "doppler"),
    "flot": ({"method": "flot"}, None),
    # temporal DiFF (diff_model.model.temporal) over the causal and the centred window
    "DiFF-T causal": (temporal_fields(CAUSAL_WINDOW), "doppler"),
    "DiFF-T centred": (temporal_fields(CENTRED_WINDOW), "doppler"),
}
#: Name prefix of the full model's extra-seed runs (reported for the spread, not in Table II).
SEED_RUN = "DiFF seed "
#: The default data: 4096 training pairs, as 128 subjects x 33 frames, since the temporal
#: models' windows (up to 10 frames) need sequences several windows long (the previous
#: 512 x 9 held no centred window whole); the study's scaling runs found DiFF's gain over
#: its prior to grow with the pairs, whether from subjects or frames. 464 test pairs of
#: 16 subjects, the same subjects as before.
BENCH_TRAIN_SUBJECTS, BENCH_TRAIN_FRAMES = 128, 33
BENCH_TEST_SUBJECTS, BENCH_TEST_FRAMES = 16, 30
BENCH_EPOCHS = 12
#: Epochs in a row that must lower a run's validation EPE3D beyond its interval for it to
#: go on (``TrainConfig.stop_when_flat``); 0: every run trains the BENCH_EPOCHS of its
#: cosine schedule and its learning curve says from which epoch on the rest did not pay.
#: A stop before the schedule ends cuts it while the learning rate is still high: on this
#: data, with 16 validation subjects, DiFF's validation EPE3D moved by up to 0.46 mm from
#: one epoch to the next, and both rules tried stopped a curve whose last epoch was still
#: lower than every earlier one beyond the interval (epoch 3 against 1: stopped after 3;
#: the mean of 5-6 against 3-4: stopped after 6). The 12-epoch curves of diff12 and of
#: the temporal benchmark's DiFF flattened from epoch 6-7 on.
BENCH_STOP_WHEN_FLAT = 0
#: Epochs averaged on each side of that comparison when it is on (``TrainConfig.flat_window``):
#: one epoch against one reads the noise above as a flat curve.
BENCH_FLAT_WINDOW = 2
#: Validation subjects (unseen, under test/lab2/, as many as test subjects): the learning
#: curves and the training length are measured on them, never on the test subjects.
VAL_SCENE = "lab2"
#: Validation pairs scored after every epoch (evenly spaced over the validation subjects).
LOG_VAL_SAMPLES = 160
ABLATION_ROWS = {
    "DiFF": "DiFF (full model)",
    "DiFF w/o Doppler prior": "w/o Doppler prior",
    "DiFF with MLP": "Using MLP",
    "DiFF static conditioning": "Static conditioning",
}


def _milliflow_section(out: Path, shards: Path, epochs: int | None, seed: int, progress: bool) -> dict:
    """DiFF on the milliFlow format: the oracle radial prior (the paper's Table I) and Gaussian."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.evaluation.evaluate import evaluate
    from diff_model.predict.baselines import NearestTarget, ZeroFlow
    from diff_model.predict.predictors import DiFFPredictor
    from diff_model.training.loop import CHECKPOINT, model_from_checkpoint, train_unless_finished

    raw, mf = out / "milliflow_raw", out / "milliflow_shards"
    if not (mf / "index.json").exists():
        write_fixture(shards, raw, max_points=100, seed=seed)
        import_milliflow(raw, mf, progress=progress)
    preds = {}
    cfg = None
    for prior in ("radial_gt", "gaussian"):
        cfg = load_config("milliflow", epochs=epochs, seed=seed, prior=prior, eval_prior=prior)
        run = out / "runs" / f"milliflow_{prior}"
        train_unless_finished(
            mf, cfg, run, f"train DiFF on the milliFlow format, prior {prior}", RunOptions(progress=progress)
        )
        model, mcfg = model_from_checkpoint(run / CHECKPOINT)
        p = DiFFPredictor(model, mcfg, prior)
        preds[p.name if prior != "gaussian" else "DiFF (no Doppler: Gaussian start)"] = p
    preds.update({"zero": ZeroFlow(), "nearest": NearestTarget()})
    res = evaluate(preds, mf, "test", progress=progress)
    return {"epochs": cfg.epochs, "methods": {k: v["aggregate"] for k, v in res.items()}}


def _variant_config(base, overrides: dict):
    model = replace(base.model, **overrides.get("model", {}))
    return replace(base, **{k: v for k, v in overrides.items() if k != "model"}, model=model)


@dataclass(frozen=True)
class BenchmarkPlan:
    """What the benchmark synthesises, trains and sweeps: ``train_subjects`` x ``frames``
    train pairs, ``test_subjects`` unseen subjects of ``test_frames`` frames (and as many
    validation subjects), the ``variants`` trained (DiFF always, ``diff_seeds`` seeds of
    it) for up to ``epochs`` (None: the config's) from the named base ``config``, each
    stopping once ``stop_when_flat`` epochs in a row did not lower its validation EPE3D
    (the mean of ``flat_window`` epochs) beyond the validation subjects' interval (0:
    every epoch), the ODE-steps sweep over ``sweep_steps`` on ``sweep_samples`` test
    pairs, and the milliFlow-format section when ``with_milliflow``. ``seed`` seeds the
    data and every training."""

    train_subjects: int = BENCH_TRAIN_SUBJECTS
    test_subjects: int = BENCH_TEST_SUBJECTS
    frames: int = BENCH_TRAIN_FRAMES
    test_frames: int | None = BENCH_TEST_FRAMES
    variants: tuple[str, ...] = tuple(VARIANTS)
    diff_seeds: int = 2
    epochs: int | None = BENCH_EPOCHS
    stop_when_flat: int = BENCH_STOP_WHEN_FLAT
    flat_window: int = BENCH_FLAT_WINDOW
    config: str = "cpu"
    sweep_samples: int = 200
    sweep_steps: tuple[int, ...] = (1, 2, 5, 10, 20)
    seed: int = 2026
    with_milliflow: bool = True

    def synth_config(self) -> SynthConfig:
        return SynthConfig(
            train_sequences=self.train_subjects,
            test_scenes=("lab1", VAL_SCENE),
            test_sequences=self.test_subjects,
            frames=self.frames,
            test_frames=self.test_frames,
            seed=self.seed,
        )

    def command(self, epochs: int, trained: list[str]) -> str:
        """The command line that makes this benchmark (``trained``: the variants' names)."""
        return (
            f"python -m pipelines.benchmark --train-subjects {self.train_subjects} --test-subjects "
            f"{self.test_subjects} --frames {self.frames} --test-frames {self.test_frames or self.frames} "
            f"--epochs {epochs} --stop-when-flat {self.stop_when_flat} --flat-window {self.flat_window} "
            f"--config {self.config} "
            f"--diff-seeds {self.diff_seeds} --variants "
            f"{shlex.quote(','.join(trained))} --seed {self.seed}" + ("" if self.with_milliflow else " --no-milliflow")
        )


PLAN = BenchmarkPlan()


@click.command(cls=GuardedCommand, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--out", type=click.Path(path_type=Path), default=Path("runs/benchmark"), show_default=True)
@click.option("--train-subjects", default=PLAN.train_subjects, show_default=True)
@click.option(
    "--test-subjects",
    default=PLAN.test_subjects,
    show_default=True,
    help="Unseen test subjects, under test/lab1/ (as many validation subjects under test/lab2/).",
)
@click.option("--frames", default=PLAN.frames, show_default=True, help="Frames per train subject.")
@click.option("--test-frames", type=int, default=PLAN.test_frames, show_default=True, help="Frames per test subject.")
@click.option(
    "--variants",
    default=",".join(PLAN.variants),
    show_default=True,
    help="Comma-separated trained methods (DiFF is always trained).",
)
@click.option(
    "--diff-seeds",
    default=PLAN.diff_seeds,
    show_default=True,
    type=click.IntRange(min=1),
    help="Seeds of the full DiFF model: the ablations are judged against their spread.",
)
@click.option("--epochs", type=int, default=PLAN.epochs, show_default=True, help="Epochs of every trained method.")
@stop_rule_options(PLAN.stop_when_flat, PLAN.flat_window)
@click.option("--config", default=PLAN.config, show_default=True, help="Base training config (cpu; paper with --full).")
@click.option("--full", is_flag=True, help="The paper config and its 200 epochs (GPU hours, not CPU).")
@click.option(
    "--sweep-samples", default=PLAN.sweep_samples, show_default=True, help="Test samples in the ODE-steps sweep."
)
@click.option("--seed", default=PLAN.seed, show_default=True)
@click.option(
    "--publish",
    type=click.Path(path_type=Path),
    default=None,
    help="Also copy the small report (Markdown, PNGs, results.json) here, e.g. pipelines/results.",
)
@click.option(
    "--changes-note",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help="A Markdown paragraph on what changed since the previously published report (as "
    "pipelines/notes/benchmark_changes.md), kept in results.json and printed in the report.",
)
@click.option("--no-milliflow", is_flag=True, help="Skip the milliFlow-format section.")
@click.option("--render-only", is_flag=True, help="Only write OUT/report.md and its plots again from OUT/results.json.")
@click.option("--quiet", is_flag=True)
def main(out, variants, full, publish, changes_note, no_milliflow, render_only, quiet, **plan):
    """Run the benchmark and write OUT/report.md."""
    if render_only:
        click.echo(f"report: {render_from_results(out, publish)}")
        return
    names = tuple(v for v in variants.split(",") if v)
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        raise click.UsageError(f"--variants: unknown {unknown} (known: {', '.join(VARIANTS)})")
    if full:
        plan.update(epochs=None, config="paper")
    plan = BenchmarkPlan(variants=names, with_milliflow=not no_milliflow, **plan)  # the other options by name
    note = ""
    if changes_note is not None:
        for output in [Path(out)] + ([Path(publish)] if publish else []):
            refuse_overlap(real(output), [real(changes_note)])
        note = read_note(changes_note)
    click.echo(f"report: {run_benchmark(out, plan, publish, progress=not quiet, changes_note=note)}")


def read_note(path: Path) -> str:
    """A note file's text, stripped; a UserError naming the file when it is not UTF-8 text."""
    try:
        return path.read_text(encoding="utf-8").strip()
    except (UnicodeDecodeError, OSError) as e:
        raise UserError(f"{path}: cannot read the note as UTF-8 text ({e})") from e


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
    # validation subjects (never the test subjects) give the learning curves; the last checkpoint is evaluated
    base = load_config(
        plan.config,
        epochs=plan.epochs,
        seed=plan.seed,
        val_split="val",
        val_max_samples=LOG_VAL_SAMPLES,
        stop_when_flat=plan.stop_when_flat,
        flat_window=plan.flat_window,
    )
    runs = training_plan(plan.variants, plan.diff_seeds, plan.seed)
    trained, configs, train_logs = train_variants(out, shards, base, runs, progress)
    curves = {
        name: [json.loads(x) for x in (variant_run(out, name) / "metrics.jsonl").read_text().splitlines()]
        for name in runs
        if not name.startswith(SEED_RUN)
    }
    click.echo("[benchmark] evaluate every method on the test split")
    results, oracle_name = evaluate_all(trained, shards, progress)
    click.echo("[benchmark] ODE-steps sweep")
    model, cfg, _ = trained["DiFF"]
    sweep = steps_sweep(model, cfg, shards, plan.sweep_steps, plan.sweep_samples)
    click.echo("[benchmark] the part track's window on the validation subjects")
    windows = window_curve(shards, "val") if any(c.get("method") == "diff-t" for c in configs.values()) else None
    click.echo("[benchmark] DiFF's spread over several starts")
    spread = spread_study(model, cfg, shards)
    milliflow = _milliflow_section(out, shards, plan.epochs, plan.seed, progress) if plan.with_milliflow else None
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
        "segmentation": segmentation_scores(trained, shards),
        "spread": spread,
        "track_windows": windows,
        "command": command,
        "base_config": base.to_dict(),
        **({"changes_note": changes_note} if changes_note else {}),
    }
    return write_benchmark_report(out, command, base, results, oracle_name, results_json, publish)


def make_benchmark_data(out: Path, plan: BenchmarkPlan, progress: bool) -> dict:
    """The synthetic root (made once), its shards and the annotation's own error against
    the synthetic truth; what results.json says of them."""
    raw, shards, scfg = out / "raw", out / "shards", plan.synth_config()
    synth = synthesise_once(out, raw, shards, scfg, progress)
    click.echo("[benchmark] prepare shards")
    prep = prepare(raw, shards, PrepareConfig(split=str(write_split(out, scfg))), progress=progress)
    click.echo("[benchmark] ground-truth fidelity against the synthetic truth")
    dataset = {
        "train_subjects": plan.train_subjects,
        "test_subjects": plan.test_subjects,
        "frames": plan.frames,
        "test_frames": plan.test_frames or plan.frames,
        "seed": plan.seed,
        "samples": prep["splits"],
    }
    return {
        "dataset": dataset,
        "synth": synth,
        "groundtruth_fidelity": groundtruth_fidelity(raw, max_pairs=300),
        "fidelity_decomposition": fidelity_decomposition(raw, max_pairs=300),
    }


def curve_summaries(curves: dict[str, list[dict]]) -> dict:
    """Each run's validation curve as results.json keeps it, and its intervals."""
    kept = ("epoch", "samples_seen", "loss", "val_epe3d_mm", "val_doppler_epe3d_mm")
    return {
        "learning_curves": {n: [{k: e.get(k) for k in kept} for e in c] for n, c in curves.items()},
        "curve_intervals": {n: curve_intervals(c) for n, c in curves.items()},
    }


def paired_scores(per_sample: dict[str, list[dict]]) -> dict:
    """What results.json keeps of the per-pair errors: the intervals over test subjects,
    the per-subject table, the ablations' paired differences, and the columns themselves."""
    return {
        "intervals": method_intervals(per_sample),
        "per_subject": per_subject_table(per_sample),
        "ablation_pairs": {
            n: paired_against(per_sample, n, "DiFF")
            for n in per_sample
            if n in ABLATION_ROWS and n != "DiFF" or n.startswith(SEED_RUN)
        },
        "per_pair": per_pair_columns(per_sample),
    }


def render_from_results(
    out: Path, publish: Path | None = None, command: str | None = None, results: dict | None = None
) -> Path:
    """report.md and its plots again from ``out/results.json`` (or its content
    ``results``) alone (its per-pair columns give back every method's per-sample rows):
    nothing is trained, predicted or scored."""

    res = results if results is not None else json.loads((Path(out) / "results.json").read_text())
    results = results_from_columns(res)
    oracle_name = res.get("oracle_name") or next(n for n in results if "oracle" in n)
    # the base config every variant overrides (a run from before it was stored: the full model's own)
    base = from_dict(res.get("base_config") or res["configs"]["DiFF"])
    return write_benchmark_report(Path(out), command or res["command"], base, results, oracle_name, res, publish)


def write_split(out: Path, scfg) -> Path:
    """The split file of the benchmark's root: train subjects train, test/lab1 test, the
    VAL_SCENE subjects val."""

    return atomic_write(out / "split.json", scene_splits(scfg, {VAL_SCENE: "val"}))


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


def synthesise_once(out: Path, raw: Path, shards: Path, scfg, progress: bool) -> dict | None:
    """The synthetic root, made once per benchmark folder (``raw.done`` marks it)."""

    stamp = out / "raw.done"
    if stamp.exists():
        return None
    click.echo("[benchmark] synthesise the dataset")
    syn = synthesize(raw, scfg, overwrite=True, progress=progress)
    shutil.rmtree(shards, ignore_errors=True)
    stamp.write_text("ok\n")
    return syn


def variant_run(out: Path, name: str) -> Path:
    """The run folder of a training-plan entry."""
    return out / "runs" / name.replace(" ", "_").replace("/", "")


def training_plan(variants, diff_seeds: int, seed: int) -> dict:
    """name -> (config overrides, test-time prior): DiFF, the full model's extra seeds
    ('DiFF seed S'), then the chosen VARIANTS in their order."""
    plan = {"DiFF": VARIANTS["DiFF"]}
    plan.update({f"{SEED_RUN}{seed + j}": ({"seed": seed + j}, "doppler") for j in range(1, diff_seeds)})
    plan.update({name: VARIANTS[name] for name in VARIANTS if name in variants and name != "DiFF"})
    return plan


def train_variants(out: Path, shards: Path, base, plan: dict, progress: bool):
    """Every ``plan`` entry trained (unless finished) from ``base``: name -> (model,
    config, test-time prior), their configs, and the logs of trainings run now."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.training.loop import CHECKPOINT, model_from_checkpoint, train_unless_finished

    trained, configs, train_logs = {}, {}, {}
    for name, (over, prior) in plan.items():
        cfg = _variant_config(base, over)
        run = variant_run(out, name)
        last = train_unless_finished(shards, cfg, run, f"train {name}", RunOptions(progress=progress))
        if last is not None:
            train_logs[name] = last
        model, cfg = model_from_checkpoint(run / CHECKPOINT)
        trained[name] = (model, cfg, prior)
        configs[name] = cfg.to_dict()
    return trained, configs, train_logs


def evaluate_all(trained: dict, shards: Path, progress: bool):
    """Every trained method, DiFF from the oracle radial prior (labelled so) and the
    untrained baselines on the test split; returns the results and the oracle's name."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.evaluation.evaluate import evaluate
    from diff_model.predict.baselines import UNTRAINED
    from diff_model.predict.methods import predictor_for
    from diff_model.predict.predictors import DiFFPredictor

    preds = {
        name: predictor_for(model, cfg, prior)
        for name, (model, cfg, prior) in trained.items()
        if cfg.method != "diff-t"
    }
    preds.update(temporal_predictors(trained))
    model, cfg, _ = trained["DiFF"]
    oracle = DiFFPredictor(model, cfg, prior="radial_gt")  # reported apart, labelled as an oracle
    preds[oracle.name] = oracle
    preds.update({k: c() for k, c in UNTRAINED.items()})
    return evaluate(preds, shards, "test", progress=progress, gt_confidence=True), oracle.name


def temporal_predictors(trained: dict) -> dict:
    """For every trained temporal DiFF, named with its protocol and window: the model,
    its track start alone (predicted labels, no flow network), and the hand-built track
    on the shards' own labels (an oracle, named so), over the same window."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.predict.baselines import PartTrack
    from diff_model.predict.methods import predictor_for

    preds = {}
    for model, cfg, prior in (v for v in trained.values() if v[1].method == "diff-t"):
        for p in (
            predictor_for(model, cfg, prior),
            predictor_for(model, cfg, prior, steps=0),
            PartTrack(cfg.model.window_offsets, cfg.model.parts),
        ):
            preds[p.name] = p
    return preds


def segmentation_scores(trained: dict, shards: Path) -> dict:
    """Each temporal DiFF's part-label accuracy on frame K of every test pair, overall
    and per part (``diff_model.evaluation.metrics.segmentation_accuracy``), keyed by the model's name."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.data.pairs import open_split
    from diff_model.predict.methods import predictor_for

    ds = open_split(shards, "test")
    names = list(ds.attrs().part_names)
    samples = [ds[i] for i in range(len(ds))]  # frame K's labels are all the head is scored on
    out = {}
    for model, cfg, prior in (v for v in trained.values() if v[1].method == "diff-t" and v[1].model.parts):
        p = predictor_for(model, cfg, prior)
        out[p.name] = segmentation_accuracy([p.segment(s) for s in samples], [s["part"] for s in samples], names)
    return out


def steps_sweep(model, cfg, shards: Path, sweep_steps, sweep_samples: int) -> dict:
    """EPE3D and time per sample of DiFF against the number of Euler steps."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.evaluation.evaluate import evaluate
    from diff_model.predict.predictors import DiFFPredictor

    sweep = {}
    for steps in sweep_steps:
        r = evaluate(
            {"DiFF": DiFFPredictor(model, cfg, "doppler", steps)},
            shards,
            "test",
            progress=False,
            max_samples=sweep_samples,
        )
        sweep[str(steps)] = {k: r["DiFF"]["aggregate"][k] for k in ("epe3d_mm", "time_ms", "samples")}
    return sweep


def _fidelity_rows(fidelity: dict) -> list[str]:
    rows = ["| solver | mean (mm) | median (mm) | p95 (mm) | worst part (mean mm) |", "|---|---|---|---|---|"]
    for solver, d in fidelity["solvers"].items():
        a = d["all"]
        worst = max(((v["mean"], k) for k, v in d.items() if k != "all"))
        rows.append(
            f"| {solver} | {a['mean']:.2f} | {a['median']:.2f} | {a['p95']:.2f} | {worst[1]} ({worst[0]:.1f}) |"
        )
    return rows


def tail_rows(rows: dict) -> list[str]:
    """The per-point error tail of each method: p95 and p99 (mm) beside EPE3D and Strict."""
    md = [
        "Per-point error tail (all test points pooled):",
        "",
        "| Model | EPE3D (mm) | Acc3D Strict (%) | p95 (mm) | p99 (mm) |",
        "|---|---|---|---|---|",
    ]
    md += [
        f"| {k} | {v['epe3d_mm']:.2f} | {v['acc3d_strict']:.2f} | {v.get('point_epe_p95_mm', float('nan')):.2f} | "
        f"{v.get('point_epe_p99_mm', float('nan')):.2f} |"
        for k, v in rows.items()
    ]
    return md


def learning_curves_plot(curves: dict, out_png: Path) -> Path:
    """Validation EPE3D after every epoch of each trained method, and the Doppler prior's."""

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for name, log in curves.items():
        ax.plot([e["epoch"] for e in log], [e["val_epe3d_mm"] for e in log], "o-", label=name, lw=1.5)
    prior = next((log for log in curves.values() if log and log[-1].get("val_doppler_epe3d_mm")), None)
    if prior:
        ax.axhline(prior[-1]["val_doppler_epe3d_mm"], color="k", ls=":", label="Doppler prior alone")
    log_axes(ax, "epoch", "validation EPE3D (mm)", log="y")
    return save_figure(fig, out_png, 100)


def _stat(v: dict) -> str:
    return f"{v['mean']:.2f} / {v['median']:.2f} / {v['p95']:.2f}" if v.get("n") else "–"


def decomposition_rows(dec: dict) -> list[str]:
    """The fidelity decomposition as Markdown: causes per solver, the three flow rules
    with the goals, the error against distance to the nearest joint, the worst parts."""

    md = [
        "Each return's error splits exactly into (a) *label*: the wrong part's motion, (b) *skin*: the rigid "
        "part transform applied to the true surface point against that point's true motion, (c) *offset*: "
        "(R - I) e, moving the quantised return's offset e from the surface rigidly. Mean / median / p95, mm:",
        "",
        "| solver | wrong labels | (a) label | (b) skin | (c) offset | total (rigid flow) |",
        "|---|---|---|---|---|---|",
    ]
    for solver, d in dec["solvers"].items():
        a = d["all"]
        md.append(
            f"| {solver} | {d['label_wrong_share'] * 100:.1f} % | {_stat(a['term_label'])} | "
            f"{_stat(a['term_skin'])} | {_stat(a['term_offset'])} | {_stat(a['term_total'])} |"
        )
    d = dec["solvers"]["kinematic"]
    a = d["all"]
    goal_med = MEDIAN_GOAL_TIMES_OFFSET * a["term_offset"]["median"]
    goal_p95 = (1 - P95_GOAL_CUT) * P95_BEFORE_MM
    md += [
        "",
        "Flow rules against the truth (kinematic transforms; `prepare --flow rigid|mesh|blend`), mean / median / "
        "p95, mm:",
        "",
        "| flow | error |",
        "|---|---|",
    ]
    md += [
        f"| {rule}{' (default, the paper)' if rule == 'rigid' else ''} | {_stat(a['flow_' + rule])} |"
        for rule in ("rigid", "mesh", "blend")
    ]
    g = d["goals"]
    md += [
        "",
        f"Best: **{d['best_flow']}**. Goal: median at most {MEDIAN_GOAL_TIMES_OFFSET}x the offset term's "
        f"({goal_med:.2f} mm): **{'met' if g['median_goal_met'] else 'not met'}** "
        f"({a['flow_' + d['best_flow']]['median']:.2f}). Goal: p95 at most {goal_p95:.2f} mm (30 % below "
        f"{P95_BEFORE_MM} mm): **{'met' if g['p95_goal_met'] else 'not met'}** "
        f"({a['flow_' + d['best_flow']]['p95']:.2f}).",
        "",
        "| distance to nearest joint | returns | rigid median | mesh median | blend median | (c) offset median |",
        "|---|---|---|---|---|---|",
    ]
    for b, v in d["per_joint_distance"].items():
        md.append(
            f"| {b} | {v['term_total'].get('n', 0)} | {v['flow_rigid'].get('median', 0):.2f} | "
            f"{v['flow_mesh'].get('median', 0):.2f} | {v['flow_blend'].get('median', 0):.2f} | "
            f"{v['term_offset'].get('median', 0):.2f} |"
        )
    worst = sorted(d["per_part"].items(), key=lambda kv: -kv[1]["term_total"]["mean"])[:6]
    md += [
        "",
        "| part (worst by mean) | (a) label | (b) skin | (c) offset | rigid | mesh |",
        "|---|---|---|---|---|---|",
    ]
    md += [
        f"| {p} | {_stat(v['term_label'])} | {_stat(v['term_skin'])} | {_stat(v['term_offset'])} | "
        f"{_stat(v['flow_rigid'])} | {_stat(v['flow_mesh'])} |"
        for p, v in worst
    ]
    return md


def confidence_rows(dec: dict, aggregates: dict) -> list[str]:
    """How far each return's ground truth can be trusted: the coverage of gt_error_bound_m
    against the synthetic truth (kinematic solver, rigid rule), where the wrong labels lie
    by label margin, and every method on the trusted and the mislabel-prone returns."""

    c = dec["solvers"].get("kinematic", {}).get("confidence")
    if not c:
        return []
    a, w = c["all"], c["wrong_labels"]
    worst = sorted(c["per_part"].items(), key=lambda kv: kv[1]["coverage_pct"])[:4]
    md = [
        "### How far to trust each return's ground truth",
        "",
        "Each return carries `gt_error_bound_m`, a bound on its annotation error (offset (R - I)e bounded by the "
        "radar cell at its range, plus the part's largest mesh residual, plus the rival part's motion where the "
        "label margin is under 2 cm; `mmflow_data/confidence.py`), and `label_margin_m`. Against the synthetic "
        f"truth over {dec['pairs']} pairs, the bound covers the true error at **{a['coverage_pct']:.1f} %** of "
        f"{a['returns']} returns (goal: 95 %); its median is {a['median_bound_mm']:.2f} mm against a median error "
        f"of {a['median_error_mm']:.2f} mm. Least covered parts: "
        + ", ".join(f"{p} {v['coverage_pct']:.1f} %" for p, v in worst)
        + ".",
        "",
        f"{w['share_pct']:.1f} % of the returns carry a wrong part label; the bound covers "
        f"{w['coverage_pct']:.1f} % of them. By label margin:",
        "",
        "| margin below | wrong labels | all returns |",
        "|---|---|---|",
    ]
    md += [
        f"| {m} | {w['below_margin_pct'][m]:.1f} % | {w['all_below_margin_pct'][m]:.1f} % |"
        for m in w["below_margin_pct"]
    ]
    table = confidence_table(aggregates)
    if table:
        md += [
            "",
            "Every method on the test pairs' returns by the ground truth's confidence (`diff-model eval "
            "--gt-confidence`), EPE3D (mm) / Acc3D Strict (%) pooled over returns; the plain metrics above stay "
            "the headline:",
            "",
            table,
        ]
    return md + [""]


def flot_sentence(aggregates: dict, scale: float | dict | None) -> list[str]:
    """Whether FLOT, trained under DiFF's protocol, beats zero flow, with its output scale."""
    if "flot" not in aggregates:
        return []
    f, z = aggregates["flot"]["epe3d_mm"], aggregates["zero"]["epe3d_mm"]
    said = "beats" if f < z else "**loses to**"
    return [
        f"FLOT, trained with the same data, epochs and schedule as DiFF, {said} zero flow ({f:.2f} against "
        f"{z:.2f} mm); its mean |prediction| is {scale_words(scale)}x the ground truth's, and its learning curve is "
        "below."
    ]


def ablation_judgement(d: float, spread: float, seeds: int, paired: dict | None) -> str:
    """An ablation against the full model: beyond the seed spread, and (with ``paired``,
    its difference to DiFF on the same test pairs) beyond the paired interval over test
    subjects; 'worse' or 'better' only when both say so."""

    if seeds < 2:
        return f"{d:+.2f} mm (one seed of the full model: no spread to judge by)"
    judged = against_spread(d, spread)
    if paired is not None:
        lo, hi = paired["ci95"]
        sign = "worse" if lo > 0 else "better" if hi < 0 else "within"
        interval = f", paired interval against the first seed's run [{lo:+.2f}, {hi:+.2f}] mm over test subjects"
        judged = judged if judged == sign else "within"
    else:
        interval = ""
    if judged == "within":
        return (
            f"**not** worse beyond the seed spread and the subjects' interval ({d:+.2f} mm against the seeds' "
            f"mean, spread {spread:.2f}{interval})"
        )
    return (
        f"{'worse' if judged == 'worse' else '**better**'} by {abs(d):.2f} mm than the seeds' mean, beyond the "
        f"seed spread ({spread:.2f}){interval}"
    )


def ablation_rows(aggregates: dict, pairs: dict | None = None) -> list[str]:
    """Table III with the full model's seed-to-seed spread (max - min of EPE3D over its
    seeds) and, per ablation, whether it is worse than the full model's mean by more, and
    by more than the paired interval of its difference over test subjects (``pairs``)."""
    full = [aggregates["DiFF"]["epe3d_mm"]] + [v["epe3d_mm"] for k, v in aggregates.items() if k.startswith(SEED_RUN)]
    mean, spread = float(sum(full) / len(full)), float(max(full) - min(full))
    md = [
        "| Configuration | EPE3D (mm) ↓ | against the full model |",
        "|---|---|---|",
        f"| DiFF (full model) | {aggregates['DiFF']['epe3d_mm']:.2f} | {len(full)} seed(s): "
        + ", ".join(f"{e:.2f}" for e in full)
        + f"; mean {mean:.2f}, spread {spread:.2f} |",
    ]
    for key, label in ABLATION_ROWS.items():
        if key == "DiFF" or key not in aggregates:
            continue
        said = ablation_judgement(aggregates[key]["epe3d_mm"] - mean, spread, len(full), (pairs or {}).get(key))
        md.append(f"| {label} | {aggregates[key]['epe3d_mm']:.2f} | {said} |")
    return md


def milliflow_rows(mf: dict) -> list[str]:
    """The Table I section: DiFF on the milliFlow format."""

    return [
        "## Table I layout: milliFlow format",
        "",
        "The same synthetic pairs written in the milliFlow release format (at most 100 points per cloud, "
        "intensity only, no Doppler), imported with `mmflow import-milliflow` and trained with the `milliflow` "
        f"config ({mf['epochs']} epochs). The paper's Table I row uses the radial projection of the "
        "ground truth at test time: an oracle, labelled so. The honest no-Doppler variant starts from noise.",
        "",
        table_ii(mf["methods"], "milliFlow format — rows marked oracle use the oracle radial prior"),
        "",
    ]


#: The temporal model's targets: EPE3D as a ratio to the measured Doppler prior's, per
#: protocol.
TEMPORAL_TARGETS = {"causal": 0.65, "centred": 0.5}


def temporal_rows(honest: dict, intervals: dict | None, segmentation: dict) -> list[str]:
    """The temporal section: each protocol's temporal DiFF beside its track start with
    predicted labels, the ratios to the prior with their intervals and targets, and the
    segmentation head's accuracy."""
    names = [n for n in honest if n.startswith(("DiFF-T", "part track"))]
    if not names:
        return []
    prior = honest["doppler"]
    md = [
        "## Temporal DiFF",
        "",
        "The same test pairs as every row above. *Causal* sees frames up to K + 1 (online use); *centred* also "
        "frames after K + 1 (offline annotation: its latency is in its name). The track rows are DiFF-T's start "
        "state alone: the measured Doppler prior plus the tangential velocity of each point's part, fitted over "
        "the window with the labels DiFF-T's segmentation head predicts.",
        "",
        "| Method | EPE3D (mm) | ÷ Doppler prior [95 % interval] | Acc3D Strict (%) | target ÷ prior |",
        "|---|---|---|---|---|",
    ]
    for n in names:
        m = honest[n]
        ratio = m["epe3d_mm"] / prior["epe3d_mm"]
        ci = ((intervals or {}).get("methods", {}).get(n, {}).get("ratio_to_prior") or {}).get("ci95")
        kind = "centred" if "centred" in n else "causal"
        target = TEMPORAL_TARGETS[kind] if n.startswith("DiFF-T") else None
        md.append(
            f"| {n} | {m['epe3d_mm']:.2f} | {ratio:.2f}"
            + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")
            + f" | {m['acc3d_strict']:.2f} (prior {prior['acc3d_strict']:.2f}) | "
            + (f"≤ {target:.2f}: {'met' if ratio <= target else '**not met**'}" if target else "–")
            + " |"
        )
    md.append("")
    for n, seg in segmentation.items():
        parts = sorted(seg["per_part"].items(), key=lambda kv: -kv[1]["points"])
        md.append(
            f"Segmentation head of {n}: {seg['accuracy']:.1f} % of {seg['points']} test points labelled with "
            "their annotated part; recall per part (its test points): "
            + ", ".join(f"{k} {v['recall']:.0f} % ({v['points']})" for k, v in parts)
            + "."
        )
    return md + [""]


def two_frame_verdict(honest: dict) -> str:
    """The two-frame DiFF against the baselines that see the same two frames; the
    temporal rows, which see more, are compared in their own section."""

    two_frame = {k: v for k, v in honest.items() if not k.startswith("part track")}
    temporal = len(two_frame) < len(honest) or any(k.startswith("DiFF-T") for k in honest)
    return verdict(two_frame) + (
        " (Among the methods that see two frames; the temporal rows, which see more, "
        "are compared in the temporal section.)"
        if temporal
        else ""
    )


def write_benchmark_report(
    out: Path, command: str, base, results: dict, oracle_name: str, res: dict, publish: Path | None
) -> Path:
    """report.md, the plots and results.json (with the aggregates), copied to ``publish``."""
    aggregates = {k: v["aggregate"] for k, v in results.items()}
    honest = {k: v for k, v in aggregates.items() if "oracle" not in k and not k.startswith(SEED_RUN)}
    figures = {
        "cum": cumulative_epe_plot(
            {k: v for k, v in results.items() if k in honest},
            out / "cumulative_epe.png",
            "Cumulative per-sample EPE3D, synthetic test subjects",
        ),
        "sw": steps_plot(res["ode_steps"], out / "ode_steps.png"),
        "lc": learning_curves_plot(res["learning_curves"], out / "learning_curves.png"),
        "rel": reliability_plot(res["spread"], out / "reliability.png") if res.get("spread") else None,
    }
    write_json(out / "results.json", {**res, "methods": aggregates})
    intervals = res.get("intervals")
    md = [
        *_header_rows(command, base, res),
        "## Table II layout",
        "",
        table_ii(honest),
        "",
        two_frame_verdict(honest),
        against_prior(honest, intervals=intervals),
        *flot_sentence(honest, res.get("flot_output_scale")),
        "",
        *(interval_rows(intervals, honest) + [""] if intervals else []),
        *tail_rows(honest),
        "",
        *_per_subject_section(res, honest),
        *temporal_rows(honest, intervals, res.get("segmentation") or {}),
        *(window_rows(res["track_windows"]) if res.get("track_windows") else []),
        "With the ground truth at test time (oracles, for reference only): DiFF from the ground-truth radial prior, "
        "and the part track on the annotation's own part labels:",
        "",
        table_ii({k: v for k, v in aggregates.items() if "oracle" in k}),
        "",
        "## Table III layout (ablations)",
        "",
        *ablation_rows(aggregates, res.get("ablation_pairs")),
        "",
        "## Cumulative EPE3D",
        "",
        f"![cumulative EPE3D]({figures['cum'].name})",
        "",
        *_training_rows(res, figures),
        *_groundtruth_rows(res, aggregates),
        *(milliflow_rows(res["milliflow"]) if res["milliflow"] else []),
    ]
    report = atomic_write(out / "report.md", "\n".join(md) + "\n")
    click.echo("\n".join(md[7:12]))
    if publish:
        Path(publish).mkdir(parents=True, exist_ok=True)
        for f in (report, *[f for f in figures.values() if f], out / "results.json"):
            shutil.copy2(f, Path(publish) / f.name)
    return report


def _per_subject_section(res: dict, honest: dict) -> list[str]:
    """Each test subject's prior error and every method's ratio to it (if kept)."""
    if not res.get("per_subject"):
        return []
    return [
        "## Per test subject",
        "",
        "Which people drive the means: each subject's prior error, its prior ÷ zero flow (low: the subject moves "
        "along the line of sight, which Doppler sees), and each method's ratio to the prior on that subject's "
        "pairs.",
        "",
        *per_subject_rows(res["per_subject"], honest),
        "",
    ]


def _header_rows(command: str, base, res: dict) -> list[str]:
    """How the benchmark was made, what changed since the last one, and its data."""
    info, data = res["machine"], res["dataset"]
    return [
        "# Benchmark: DiFF and baselines on synthetic mmBody",
        "",
        f"Made by `{command}` in {res['seconds_total'] / 60:.0f} min over {res['invocations']} invocation(s) of this "
        f"resumable run on {info['device']} ({info['processor']}, "
        f"torch {info['torch']}, commit {info['git_commit']}). Times are measured on this CPU, not claims about GPUs.",
        "",
        *([res["changes_note"], ""] if res.get("changes_note") else []),
        f"Data: {data['train_subjects']} train subjects with {data['frames']} frames each and "
        f"{data['test_subjects']} unseen test subjects with {data.get('test_frames', data['frames'])} frames each "
        f"({data['samples']} samples). Every trained method uses the `{base.name}` config with "
        + (
            f"{base.epochs} epochs"
            if not base.stop_when_flat
            else f"up to {base.epochs} epochs, each stopping once {base.stop_when_flat} epochs in a row did not "
            f"lower its validation EPE3D{flat_window_words(base.stop_when_flat, base.flat_window)} beyond its paired "
            "95 % interval over the validation subjects (the epochs each ran are its learning curve's)"
        )
        + f", batch size {base.batch_size}, N = {base.n_points}. DiFF variants start from the "
        "measured Doppler prior at test time (the w/o-prior ablation from Gaussian noise).",
        "",
    ]


def flot_scale_words(scale: float | dict | None) -> str:
    """The learning-curve section's sentence on FLOT's output scale ('' without FLOT); the
    pairs it was measured on where results.json keeps them with the interval."""
    if scale is None:
        return ""
    basis = f" ({scale['pairs']} pairs evenly spaced; paired interval over subjects)" if isinstance(scale, dict) else ""
    return f" FLOT's mean predicted |flow| is {scale_words(scale)} times the ground truth's on the test split{basis}."


def _training_rows(res: dict, figures: dict) -> list[str]:
    """The learning curves, DiFF's spread and the ODE-steps sweep."""
    sweep, flot_scale = res["ode_steps"], res.get("flot_output_scale")
    sweep_t = ["| ODE steps | EPE3D (mm) | time (ms per sample) |", "|---|---|---|"]
    sweep_t += [f"| {s} | {v['epe3d_mm']:.2f} | {v['time_ms']:.2f} |" for s, v in sweep.items()]
    return [
        "## Learning curves",
        "",
        f"Validation EPE3D ({LOG_VAL_SAMPLES} pairs evenly spaced over {res['dataset']['test_subjects']} validation "
        "subjects, unseen and apart from the test subjects) after every epoch; the last checkpoint is what the tables "
        "evaluate, and nothing is selected on the test subjects." + flot_scale_words(flot_scale),
        "",
        f"![learning curves]({figures['lc'].name})",
        "",
        *[
            line
            for name, curve in (res.get("curve_intervals") or {}).items()
            if not name.startswith(SEED_RUN)
            for line in curve_rows(name, curve, res["configs"].get(name)) + [""]
        ],
        *(spread_rows(res["spread"], figures["rel"].name) if figures["rel"] else []),
        f"## ODE steps (DiFF, first {next(iter(sweep.values()))['samples']} test samples)",
        "",
        *sweep_t,
        "",
        f"![ODE steps]({figures['sw'].name})",
        "",
    ]


def _groundtruth_rows(res: dict, aggregates: dict) -> list[str]:
    """The annotation's own error against the synthetic truth, its sources and its confidence."""
    return [
        "## Ground-truth fidelity",
        "",
        f"Error of the annotation itself, |s_i - true displacement| over {res['groundtruth_fidelity']['pairs']} pairs, "
        "measured against the synthetic truth sidecar (real mmBody has no such truth):",
        "",
        *_fidelity_rows(res["groundtruth_fidelity"]),
        "",
        "### Where the error comes from",
        "",
        *decomposition_rows(res["fidelity_decomposition"]),
        "",
        *confidence_rows(res["fidelity_decomposition"], aggregates),
    ]


if __name__ == "__main__":
    main()
