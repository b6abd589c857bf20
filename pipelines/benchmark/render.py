"""The benchmark's report: report.md and its plots, rendered from results.json alone
(``render_from_results``); nothing here trains, predicts or scores."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import click

from diff_model.config import from_dict
from diff_model.evaluation.metrics import table_ii
from mmflow_data.files import atomic_write
from mmflow_data.markdown import table
from mmflow_data.plotting import pyplot, save_figure

from ..report_blocks import (
    against_prior,
    against_spread,
    cumulative_epe_plot,
    curve_rows,
    flat_window_words,
    interval_rows,
    log_axes,
    per_subject_rows,
    results_from_columns,
    scale_words,
    steps_plot,
    verdict,
    write_json,
)
from .plan import LOG_VAL_SAMPLES, SEED_RUN
from .render_groundtruth import groundtruth_rows
from .render_history import history_rows
from .render_segmentation import confusion_plot
from .render_spread import reliability_plot, spread_rows
from .render_temporal import (
    end_time_rows,
    rigid_track_rows,
    start_subject_rows,
    temporal_pair_rows,
    temporal_rows,
    translation_bound_rows,
    window_rows,
)

#: Table III's rows: each trained variant and the label it is reported under.
ABLATION_ROWS = {
    "DiFF": "DiFF (full model)",
    "DiFF w/o Doppler prior": "w/o Doppler prior",
    "DiFF with MLP": "Using MLP",
    "DiFF static conditioning": "Static conditioning",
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


def tail_rows(rows: dict) -> list[str]:
    """The per-point error tail of each method: p95 and p99 (mm) beside EPE3D and Strict."""
    md = ["Per-point error tail (all test points pooled):", ""]
    body = [
        [k, f"{v['epe3d_mm']:.2f}", f"{v['acc3d_strict']:.2f}", f"{v.get('point_epe_p95_mm', float('nan')):.2f}"]
        + [f"{v.get('point_epe_p99_mm', float('nan')):.2f}"]
        for k, v in rows.items()
    ]
    return md + table(["Model", "EPE3D (mm)", "Acc3D Strict (%)", "p95 (mm)", "p99 (mm)"], body)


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
    seeds = f"{len(full)} seed(s): " + ", ".join(f"{e:.2f}" for e in full) + f"; mean {mean:.2f}, spread {spread:.2f}"
    rows = [["DiFF (full model)", f"{aggregates['DiFF']['epe3d_mm']:.2f}", seeds]]
    for key, label in ABLATION_ROWS.items():
        if key == "DiFF" or key not in aggregates:
            continue
        said = ablation_judgement(aggregates[key]["epe3d_mm"] - mean, spread, len(full), (pairs or {}).get(key))
        rows.append([label, f"{aggregates[key]['epe3d_mm']:.2f}", said])
    return table(["Configuration", "EPE3D (mm) ↓", "against the full model"], rows)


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


def oracle_sentence(aggregates: dict) -> str:
    """What the oracle table holds: DiFF from the ground-truth radial prior, the part track on
    the annotation's labels, and DiFF-T from that track where the results have it."""
    rows = ["DiFF from the ground-truth radial prior", "the part track on the annotation's own part labels"]
    if any(k.startswith("DiFF-T") and "oracle" in k for k in aggregates):
        rows.append("DiFF-T run from that track")
    listed = ", ".join(rows[:-1]) + ", and " + rows[-1]
    return f"With the ground truth at test time (oracles, for reference only): {listed}:"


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
        "seg": confusion_plot(res.get("segmentation") or {}, out / "part_confusion.png"),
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
        *temporal_rows(
            honest,
            intervals,
            res.get("segmentation") or {},
            figures["seg"],
            [
                *temporal_pair_rows(results),
                *start_subject_rows(results, {r["label"]: i for i, r in res.get("rows", {}).items()}),
            ],
        ),
        *(window_rows(res["track_windows"]) if res.get("track_windows") else []),
        *(rigid_track_rows(res["rigid_track"]) if res.get("rigid_track") else []),
        *history_rows(res.get("per_pair")),
        *(end_time_rows(res["ode_end_times"]) if res.get("ode_end_times") else []),
        oracle_sentence(aggregates),
        "",
        table_ii({k: v for k, v in aggregates.items() if "oracle" in k}),
        "",
        *translation_bound_rows(aggregates),
        "## Table III layout (ablations)",
        "",
        *ablation_rows(aggregates, res.get("ablation_pairs")),
        "",
        "## Cumulative EPE3D",
        "",
        f"![cumulative EPE3D]({figures['cum'].name})",
        "",
        *_training_rows(res, figures),
        *groundtruth_rows(res, aggregates),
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
        *extension_rows(res.get("extensions") or []),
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


def extension_rows(extensions: list[dict]) -> list[str]:
    """Which rows later runs added (``--extend``), each with its command, machine and
    time; the untrained baselines, scored again by each, matched the published per-pair
    errors, so every row is scored on the same pairs."""
    rows = []
    for e in extensions:
        left = e.get("left_out_pairs") or []
        rows += [
            f"Rows of {', '.join(e['variants'])} added by `{e['command']}` in {e['seconds'] / 60:.0f} min on "
            f"{e['machine']['device']} (commit {e['machine']['git_commit']}): the same data, and the same test "
            "pairs (the untrained baselines, scored again, gave the published per-pair errors"
            + (
                f" on all but {len(left)} pairs, whose points changed since the published run: "
                + ", ".join(f"{s} K = {k}" for s, k in left)
                + ". Those pairs are left out of every row; the point percentiles, the ground-truth-confidence "
                "split and the times stay as each row measured them over every pair)."
                if left
                else ")."
            ),
            "",
        ]
    return rows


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
    sweep_t = table(
        ["ODE steps", "EPE3D (mm)", "time (ms per sample)"],
        [[s, f"{v['epe3d_mm']:.2f}", f"{v['time_ms']:.2f}"] for s, v in sweep.items()],
    )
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
