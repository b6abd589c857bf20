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

from diff_model.config import (
    CAUSAL_WINDOW,
    CENTRED_WINDOW,
    LONG_CENTRED_END_TIME,
    LONG_CENTRED_WINDOW,
    RunOptions,
    from_dict,
    load_config,
    temporal_fields,
)
from diff_model.evaluation.intervals import (
    curve_intervals,
    method_intervals,
    paired_against,
    per_pair_columns,
    per_subject_table,
)
from diff_model.evaluation.metrics import segmentation_accuracy
from diff_model.training.stop_options import stop_rule_options
from mmflow_data.errors import GuardedCommand, UserError
from mmflow_data.files import atomic_write, real, refuse_overlap
from mmflow_data.milliflow import import_milliflow
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.stats import fidelity_decomposition, groundtruth_fidelity
from mmflow_data.synth import SynthConfig, synthesize
from mmflow_data.synth.milliflow_fixture import write_fixture
from mmflow_data.synth.write import TEST_SCENE, VAL_SCENE, validation_splits
from pipelines.benchmark.extend import (
    changed_pairs,
    earlier_left_out,
    merged_extensions,
    merged_results,
    merged_sections,
    require_same_data,
    without_pairs,
)
from pipelines.benchmark.render import (
    ABLATION_ROWS,
    LOG_VAL_SAMPLES,
    SEED_RUN,
    render_from_results,
    write_benchmark_report,
)
from pipelines.end_times import end_time_curves
from pipelines.report_blocks import machine_info, output_scale
from pipelines.spread_section import spread_study
from pipelines.track_windows import window_curve

#: The default data: 4096 training pairs, as 128 subjects x 33 frames, since the temporal
#: models' windows (up to 10 frames) need sequences several windows long (the previous
#: 512 x 9 held no centred window whole); the study's scaling runs found DiFF's gain over
#: its prior to grow with the pairs, whether from subjects or frames. 464 test pairs of
#: 16 subjects, the same subjects as before.
BENCH_TRAIN_SUBJECTS, BENCH_TRAIN_FRAMES = 128, 33


BENCH_TEST_SUBJECTS, BENCH_TEST_FRAMES = 16, 30


BENCH_EPOCHS = 12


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
    "DiFF-T centred 16 frames": (temporal_fields(LONG_CENTRED_WINDOW), "doppler"),
    # the causal model on a cosine schedule twice the benchmark's: its validation curve was
    # still falling at the 12-epoch run's last epoch (the learning-curve section); a count,
    # not a factor, so that its name holds under --full too
    "DiFF-T causal 24 epochs": ({**temporal_fields(CAUSAL_WINDOW), "epochs": 2 * BENCH_EPOCHS}, "doppler"),
}
#: Eval-only variants: name (no commas: --variants splits on them) -> (the trained variant
#: whose weights they use, evaluation-only overrides, ``study_factors.EVAL_ONLY_FIELDS``);
#: they train nothing. The centred network ends worse than its own 16-frame track start
#: (1.15x on the test pairs), and on the validation subjects stopping the sampler at
#: t = 0.25 scored best of 0, 0.25, 0.5, 0.75 and 1 (``pipelines.end_times``; the
#: report's end-time table).
EVAL_VARIANTS = {
    f"DiFF-T centred 16 frames t_end {LONG_CENTRED_END_TIME:g}": (
        "DiFF-T centred 16 frames",
        {"ode_end_time": LONG_CENTRED_END_TIME},
    )
}


def variant_source(name: str) -> tuple[str, dict]:
    """The variant whose run a variant trains or reuses, and its evaluation-only overrides
    (an eval-only variant: its source and ``EVAL_VARIANTS``' overrides; any other: itself, none)."""
    return EVAL_VARIANTS.get(name, (name, {}))


def variant_overrides(name: str) -> tuple[dict, str | None]:
    """A variant's training overrides and test-time prior (an eval-only one: its source's)."""
    return VARIANTS[variant_source(name)[0]]


def temporal_models(trained: dict) -> dict:
    """name -> (model, config) of the trained temporal variants (the eval-only ones are their sources')."""
    return {n: t[:2] for n, t in trained.items() if t[1].method == "diff-t" and n not in EVAL_VARIANTS}


#: Epochs in a row that must lower a run's validation EPE3D beyond its interval for it to
#: go on (``TrainConfig.stop_when_flat``); 0: every run trains its whole cosine schedule,
#: since an early stop cuts it while the learning rate is still high (on this data the
#: validation EPE3D moves by up to 0.46 mm from one epoch to the next: the learning curves
#: of pipelines/results/report.md).
BENCH_STOP_WHEN_FLAT = 0


#: Epochs averaged on each side of that comparison when it is on (``TrainConfig.flat_window``):
#: one epoch against one reads the noise above as a flat curve.
BENCH_FLAT_WINDOW = 2


def _milliflow_section(out: Path, shards: Path, epochs: int | None, seed: int, progress: bool) -> dict:
    """DiFF on the milliFlow format: the oracle radial prior (the paper's Table I) and Gaussian."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.evaluation.evaluate import evaluate
    from diff_model.predict.baselines import NearestTarget, ZeroFlow
    from diff_model.predict.predictors import DiFFPredictor
    from diff_model.training.checkpoint import CHECKPOINT, model_from_checkpoint
    from diff_model.training.loop import train_unless_finished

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
    variants: tuple[str, ...] = (*VARIANTS, *EVAL_VARIANTS)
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
            test_scenes=(TEST_SCENE, VAL_SCENE),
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
    help="Comma-separated methods: trained variants and eval-only ones (DiFF is always trained).",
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
@click.option(
    "--extend",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help="A published results.json (e.g. pipelines/results/results.json): train only --variants, score them on "
    "the same data and test pairs (checked) and write that report with their rows added; publish it with "
    "--render-only --publish.",
)
@click.option("--no-milliflow", is_flag=True, help="Skip the milliFlow-format section.")
@click.option(
    "--render-only",
    is_flag=True,
    help="Only write OUT/report.md and its plots again from OUT/results.json (with --changes-note: that note).",
)
@click.option("--quiet", is_flag=True)
def main(out, variants, full, publish, changes_note, extend, no_milliflow, render_only, quiet, **plan):
    """Run the benchmark and write OUT/report.md."""
    note = ""
    if changes_note is not None:
        refuse_outputs_over(changes_note, out, publish)
        note = read_note(changes_note)
    if render_only:  # a note given now replaces the one results.json holds
        res = read_published(Path(out) / "results.json")
        res.update({"changes_note": note} if note else {})
        click.echo(f"report: {render_from_results(out, publish, results=res)}")
        return
    names = tuple(v for v in variants.split(",") if v)
    unknown = [v for v in names if v not in VARIANTS and v not in EVAL_VARIANTS]
    if unknown:
        known = ", ".join([*VARIANTS, *EVAL_VARIANTS])
        raise click.UsageError(f"--variants: unknown {unknown} (known: {known})")
    if full:
        plan.update(epochs=None, config="paper")
    plan = BenchmarkPlan(variants=names, with_milliflow=not no_milliflow, **plan)  # the other options by name
    if extend is not None:
        check_extension(names, extend, out, publish)
        click.echo(f"report: {extend_benchmark(out, plan, extend, publish, progress=not quiet, changes_note=note)}")
        return
    click.echo(f"report: {run_benchmark(out, plan, publish, progress=not quiet, changes_note=note)}")


def check_extension(names: tuple[str, ...], published: Path, out: Path, publish: Path | None) -> None:
    """--extend adds rows to a published run: its own DiFF is not trained again, and
    neither --out nor --publish may hold or replace the published file."""
    if not names or "DiFF" in names:
        raise click.UsageError(
            "--extend adds rows to a published benchmark, whose DiFF stays: name only the variants to add, "
            "e.g. --variants 'DiFF-T causal,DiFF-T centred'"
        )
    refuse_outputs_over(published, out, publish)


def refuse_outputs_over(given: Path, out: Path, publish: Path | None) -> None:
    """OutputError unless neither ``out`` nor ``publish`` is, holds or lies inside the input ``given``."""
    for output in [Path(out)] + ([Path(publish)] if publish else []):
        refuse_overlap(real(output), [real(given)])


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
    base = base_config(plan)
    runs = training_plan(plan.variants, plan.diff_seeds, plan.seed)
    trained, configs, train_logs = train_variants(out, shards, base, runs, progress)
    curves = run_curves(out, runs)
    click.echo("[benchmark] evaluate every method on the test split")
    results, oracle_name = evaluate_all(trained, shards, progress)
    click.echo("[benchmark] ODE-steps sweep")
    model, cfg, _ = trained["DiFF"]
    sweep = steps_sweep(model, cfg, shards, plan.sweep_steps, plan.sweep_samples)
    click.echo("[benchmark] the part track's window on the validation subjects")
    windows = window_curve(shards, "val") if any(c.get("method") == "diff-t" for c in configs.values()) else None
    end_times = end_time_curves(temporal_models(trained), shards)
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
        "ode_end_times": end_times,
        "command": command,
        "base_config": base.to_dict(),
        **({"changes_note": changes_note} if changes_note else {}),
    }
    return write_benchmark_report(out, command, base, results, oracle_name, results_json, publish)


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
    trained, configs, train_logs = train_variants(out, out / "shards", base_config(plan), runs, progress)
    end_times = end_time_curves(temporal_models(trained), out / "shards")
    click.echo("[benchmark] evaluate the new rows and the untrained baselines on the test split")
    new = evaluate_new(trained, out / "shards", progress)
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
        "variants": list(runs),
        "left_out_pairs": [published["per_pair"]["pairs"][i] for i in changed],
    }
    res = {
        **published,
        **paired_scores({name: r["per_sample"] for name, r in merged.items()}),
        "configs": merged_sections(published["configs"], configs),
        "train": merged_sections(published.get("train"), train_logs),
        "learning_curves": merged_sections(published["learning_curves"], curves["learning_curves"]),
        "curve_intervals": merged_sections(published.get("curve_intervals"), curves["curve_intervals"]),
        "segmentation": merged_sections(published.get("segmentation"), segmentation_scores(trained, out / "shards")),
        "track_windows": window_curve(out / "shards", "val") if temporal else published.get("track_windows"),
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


def evaluate_new(trained: dict, shards: Path, progress: bool) -> dict:
    """The newly trained methods and the untrained baselines, which prove the pairs the
    same (``method_predictors``), on the test split."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.evaluation.evaluate import evaluate

    return evaluate(method_predictors(trained), shards, "test", progress=progress, gt_confidence=True)


def make_benchmark_data(out: Path, plan: BenchmarkPlan, progress: bool, fidelity: bool = True) -> dict:
    """The synthetic root (made once), its shards and, with ``fidelity``, the annotation's
    own error against the synthetic truth (300 pairs; an extension, which keeps the
    published one, skips it); what results.json says of them."""
    raw, shards, scfg = out / "raw", out / "shards", plan.synth_config()
    synth = synthesise_once(out, raw, shards, scfg, progress)
    click.echo("[benchmark] prepare shards")
    prep = prepare(raw, shards, PrepareConfig(split=str(write_split(out, scfg))), progress=progress)
    dataset = {
        "train_subjects": plan.train_subjects,
        "test_subjects": plan.test_subjects,
        "frames": plan.frames,
        "test_frames": plan.test_frames or plan.frames,
        "seed": plan.seed,
        "samples": prep["splits"],
    }
    if not fidelity:
        return {"dataset": dataset, "synth": synth}
    click.echo("[benchmark] ground-truth fidelity against the synthetic truth")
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


def write_split(out: Path, scfg) -> Path:
    """The split file of the benchmark's root: train subjects train, test/lab1 test, the
    VAL_SCENE subjects val."""

    return atomic_write(out / "split.json", validation_splits(scfg))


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


def variant_plan(variants) -> dict:
    """name -> (config overrides, test-time prior) of each of ``variants`` (an eval-only one:
    its source's, ``variant_overrides``), in the order of VARIANTS, then EVAL_VARIANTS."""
    return {name: variant_overrides(name) for name in (*VARIANTS, *EVAL_VARIANTS) if name in variants}


def training_plan(variants, diff_seeds: int, seed: int) -> dict:
    """name -> (config overrides, test-time prior): DiFF, the full model's extra seeds
    ('DiFF seed S'), then the chosen variants (``variant_plan``)."""
    plan = {"DiFF": VARIANTS["DiFF"]}
    plan.update({f"{SEED_RUN}{seed + j}": ({"seed": seed + j}, "doppler") for j in range(1, diff_seeds)})
    plan.update({name: v for name, v in variant_plan(variants).items() if name != "DiFF"})
    return plan


def train_variants(out: Path, shards: Path, base, plan: dict, progress: bool):
    """Every ``plan`` entry trained (unless finished) from ``base``: name -> (model,
    config, test-time prior), their configs, and the logs of trainings run now."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.training.checkpoint import CHECKPOINT, model_from_checkpoint
    from diff_model.training.loop import train_unless_finished

    trained, configs, train_logs = {}, {}, {}
    for name, (over, prior) in plan.items():
        cfg = _variant_config(base, over)
        source, eval_over = variant_source(name)
        run = variant_run(out, source)
        last = train_unless_finished(shards, cfg, run, f"train {source}", RunOptions(progress=progress))
        if last is not None:
            train_logs[name] = last
        model, cfg = model_from_checkpoint(run / CHECKPOINT)
        cfg = replace(cfg, **eval_over)
        trained[name] = (model, cfg, prior)
        configs[name] = cfg.to_dict()
    return trained, configs, train_logs


def evaluate_all(trained: dict, shards: Path, progress: bool):
    """Every trained method, DiFF from the oracle radial prior (labelled so) and the
    untrained baselines on the test split; returns the results and the oracle's name."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.evaluation.evaluate import evaluate
    from diff_model.predict.predictors import DiFFPredictor

    preds = method_predictors(trained)
    model, cfg, _ = trained["DiFF"]
    oracle = DiFFPredictor(model, cfg, prior="radial_gt")  # reported apart, labelled as an oracle
    preds[oracle.name] = oracle
    return evaluate(preds, shards, "test", progress=progress, gt_confidence=True), oracle.name


def method_predictors(trained: dict) -> dict:
    """name -> predictor: every trained method (a temporal one with its track and oracle
    rows, ``temporal_predictors``) and the untrained baselines."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.predict.baselines import UNTRAINED
    from diff_model.predict.methods import predictor_for

    preds = {
        name: predictor_for(model, cfg, prior)
        for name, (model, cfg, prior) in trained.items()
        if cfg.method != "diff-t"
    }
    preds.update(temporal_predictors(trained))
    preds.update({k: c() for k, c in UNTRAINED.items()})
    return preds


def schedule_tag(name: str) -> str:
    """', N epochs' for a variant trained on a schedule of its own (its overrides, or an
    eval-only variant's source's, set ``epochs``), so that its rows are named apart from
    the same window's model on the plan's schedule; '' for any other."""
    epochs = variant_overrides(name)[0].get("epochs")
    return f", {epochs} epochs" if epochs else ""


def _temporal_variants(trained: dict):
    """(model, config, test-time prior, ``schedule_tag``) of each trained temporal DiFF."""
    return [(*v, schedule_tag(name)) for name, v in trained.items() if v[1].method == "diff-t"]


def temporal_predictors(trained: dict) -> dict:
    """For every trained temporal DiFF, named with its protocol and window: the model,
    its track start alone (predicted labels, no flow network), and the hand-built track
    on the shards' own labels and the model run from the track on those labels (oracles,
    named so), over the same window."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.predict.baselines import PartTrack
    from diff_model.predict.predictors import TemporalPredictor

    preds = {}
    for model, cfg, prior, tag in _temporal_variants(trained):
        for p in (
            TemporalPredictor(model, cfg, prior, tag=tag),
            TemporalPredictor(model, cfg, prior, steps=0, tag=tag),
            PartTrack(cfg.model.window_offsets, cfg.model.parts),
            TemporalPredictor(model, cfg, prior, oracle_labels=True, tag=tag),
        ):
            preds[p.name] = p
    return preds


def segmentation_scores(trained: dict, shards: Path) -> dict:
    """Each temporal DiFF's part-label accuracy on frame K of every test pair, overall
    and per part (``diff_model.evaluation.metrics.segmentation_accuracy``), keyed by the model's name."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.data.pairs import open_split
    from diff_model.predict.predictors import TemporalPredictor

    ds = open_split(shards, "test")
    names = list(ds.attrs().part_names)
    samples = [ds[i] for i in range(len(ds))]  # frame K's labels are all the head is scored on
    out = {}
    for model, cfg, prior, tag in (v for v in _temporal_variants(trained) if v[1].model.parts):
        p = TemporalPredictor(model, cfg, prior, tag=tag)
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


if __name__ == "__main__":
    main()
