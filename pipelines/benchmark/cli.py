"""``python -m pipelines.benchmark``: the benchmark's command line."""

from __future__ import annotations

from pathlib import Path

import click

from diff_model.training.stop_options import stop_rule_options
from mmflow_data.cli import FLOW_OPTION, LABELS_OPTION
from mmflow_data.errors import GuardedCommand, UserError
from mmflow_data.files import real, refuse_overlap

from .plan import EVAL_VARIANTS, PLAN, VARIANTS, BenchmarkPlan
from .render import render_from_results
from .run import extend_benchmark, read_published, run_benchmark


def root_options(f):
    """The options of the benchmark's synthetic root, BenchmarkPlan fields by name (the
    benchmark's and the fidelity recipe's)."""
    opts = [
        click.option("--train-subjects", default=PLAN.train_subjects, show_default=True),
        click.option(
            "--test-subjects",
            default=PLAN.test_subjects,
            show_default=True,
            help="Unseen test subjects, under test/lab1/ (as many validation subjects under test/lab2/).",
        ),
        click.option("--frames", default=PLAN.frames, show_default=True, help="Frames per train subject."),
        click.option(
            "--test-frames", type=int, default=PLAN.test_frames, show_default=True, help="Frames per test subject."
        ),
        click.option("--seed", default=PLAN.seed, show_default=True),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


@click.command(cls=GuardedCommand, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--out", type=click.Path(path_type=Path), default=Path("runs/benchmark"), show_default=True)
@root_options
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
    help="A published results.json (e.g. pipelines/results/results.json): train only --variants (none: the "
    "untrained and oracle rows alone), score them on the same data and test pairs (checked) and write that "
    "report with their rows added; publish it with --render-only --publish.",
)
@click.option("--no-milliflow", is_flag=True, help="Skip the milliFlow-format section.")
@click.option(
    "--jobs",
    default=PLAN.jobs,
    show_default=True,
    type=click.IntRange(min=1),
    help="Trainings run at once, in worker processes sharing the cores (on 2 cores, 2: one thread each, "
    "several times the throughput of one training at two threads).",
)
@FLOW_OPTION
@LABELS_OPTION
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
    """--extend adds rows to a published run: its own DiFF is not trained again (with no
    variants it trains nothing and adds the untrained and oracle rows it lacks), and
    neither --out nor --publish may hold or replace the published file."""
    if "DiFF" in names:
        raise click.UsageError(
            "--extend adds rows to a published benchmark, whose DiFF stays: name only the variants to add, "
            "e.g. --variants 'DiFF-T causal,DiFF-T centred', or --variants '' for the untrained rows alone"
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
