"""The benchmark's report: report.md and its plots, rendered from results.json alone
(``render_from_results``); nothing here trains, predicts or scores."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import click

from diff_model.config import ODE_END_WORDS, from_dict
from diff_model.evaluation.intervals import paired_against
from diff_model.evaluation.metrics import confidence_table, table_ii
from mmflow_data.files import atomic_write
from mmflow_data.markdown import table
from mmflow_data.stats import MEDIAN_GOAL_TIMES_OFFSET, P95_BEFORE_MM, P95_GOAL_CUT
from pipelines.end_times import end_time_rows
from pipelines.history_section import history_rows
from pipelines.report_blocks import (
    against_prior,
    against_spread,
    cumulative_epe_plot,
    curve_rows,
    flat_window_words,
    interval_rows,
    log_axes,
    per_subject_rows,
    pyplot,
    results_from_columns,
    save_figure,
    scale_words,
    steps_plot,
    verdict,
    write_json,
)
from pipelines.segmentation_section import confusion_plot, segmentation_rows
from pipelines.spread_section import reliability_plot, spread_rows
from pipelines.track_windows import window_rows

#: Name prefix of the full model's extra-seed runs (reported for the spread, not in Table II).
SEED_RUN = "DiFF seed "


#: Validation pairs scored after every epoch (evenly spaced over the validation subjects).
LOG_VAL_SAMPLES = 160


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


def _fidelity_rows(fidelity: dict) -> list[str]:
    rows = []
    for solver, d in fidelity["solvers"].items():
        a = d["all"]
        worst = max(((v["mean"], k) for k, v in d.items() if k != "all"))
        rows.append(
            [solver, f"{a['mean']:.2f}", f"{a['median']:.2f}", f"{a['p95']:.2f}", f"{worst[1]} ({worst[0]:.1f})"]
        )
    return table(["solver", "mean (mm)", "median (mm)", "p95 (mm)", "worst part (mean mm)"], rows)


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
    ]
    md += table(
        ["solver", "wrong labels", "(a) label", "(b) skin", "(c) offset", "total (rigid flow)"],
        [
            [solver, f"{d['label_wrong_share'] * 100:.1f} %"]
            + [_stat(d["all"][term]) for term in ("term_label", "term_skin", "term_offset", "term_total")]
            for solver, d in dec["solvers"].items()
        ],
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
    ]
    md += table(
        ["flow", "error"],
        [
            [f"{rule}{' (default, the paper)' if rule == 'rigid' else ''}", _stat(a["flow_" + rule])]
            for rule in ("rigid", "mesh", "blend")
        ],
    )
    g = d["goals"]
    md += [
        "",
        f"Best: **{d['best_flow']}**. Goal: median at most {MEDIAN_GOAL_TIMES_OFFSET}x the offset term's "
        f"({goal_med:.2f} mm): **{'met' if g['median_goal_met'] else 'not met'}** "
        f"({a['flow_' + d['best_flow']]['median']:.2f}). Goal: p95 at most {goal_p95:.2f} mm (30 % below "
        f"{P95_BEFORE_MM} mm): **{'met' if g['p95_goal_met'] else 'not met'}** "
        f"({a['flow_' + d['best_flow']]['p95']:.2f}).",
        "",
    ]
    md += table(
        ["distance to nearest joint", "returns", "rigid median", "mesh median", "blend median", "(c) offset median"],
        [
            [b, v["term_total"].get("n", 0)]
            + [f"{v[k].get('median', 0):.2f}" for k in ("flow_rigid", "flow_mesh", "flow_blend", "term_offset")]
            for b, v in d["per_joint_distance"].items()
        ],
    )
    worst = sorted(d["per_part"].items(), key=lambda kv: -kv[1]["term_total"]["mean"])[:6]
    md += [""]
    terms = ("term_label", "term_skin", "term_offset", "flow_rigid", "flow_mesh")
    md += table(
        ["part (worst by mean)", "(a) label", "(b) skin", "(c) offset", "rigid", "mesh"],
        [[p, *(_stat(v[t]) for t in terms)] for p, v in worst],
    )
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
    ]
    md += table(
        ["margin below", "wrong labels", "all returns"],
        [
            [m, f"{w['below_margin_pct'][m]:.1f} %", f"{w['all_below_margin_pct'][m]:.1f} %"]
            for m in w["below_margin_pct"]
        ],
    )
    by_confidence = confidence_table(aggregates)
    if by_confidence:
        md += [
            "",
            "Every method on the test pairs' returns by the ground truth's confidence (`diff-model eval "
            "--gt-confidence`), EPE3D (mm) / Acc3D Strict (%) pooled over returns; the plain metrics above stay "
            "the headline:",
            "",
            by_confidence,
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


#: The temporal model's targets: EPE3D as a ratio to the measured Doppler prior's, per
#: protocol. Centred: below the part track's 0.39x on the annotation's own labels, so that
#: DiFF-T beats its own start; causal: 0.45x, from the same track's gap.
TEMPORAL_TARGETS = {"causal": 0.45, "centred": 0.38}


def temporal_rows(
    honest: dict, intervals: dict | None, segmentation: dict, figure: Path | None = None, pair_rows: list[str] = ()
) -> list[str]:
    """The temporal section: each protocol's temporal DiFF beside its track start with
    predicted labels, the ratios to the prior with their intervals and targets, the
    ``pair_rows`` (``temporal_pair_rows``), and the segmentation heads' part labels
    (``segmentation_rows``, with the confusion ``figure``)."""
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
    ]
    rows = []
    for n in names:
        m = honest[n]
        ratio = m["epe3d_mm"] / prior["epe3d_mm"]
        ci = ((intervals or {}).get("methods", {}).get(n, {}).get("ratio_to_prior") or {}).get("ci95")
        kind = "centred" if "centred" in n else "causal"
        target = TEMPORAL_TARGETS[kind] if n.startswith("DiFF-T") else None
        rows.append(
            [
                n,
                f"{m['epe3d_mm']:.2f}",
                f"{ratio:.2f}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else ""),
                f"{m['acc3d_strict']:.2f} (prior {prior['acc3d_strict']:.2f})",
                f"≤ {target:.2f}: {'met' if ratio <= target else '**not met**'}" if target else "–",
            ]
        )
    header = ["Method", "EPE3D (mm)", "÷ Doppler prior [95 % interval]", "Acc3D Strict (%)", "target ÷ prior"]
    md += table(header, rows) + [""] + list(pair_rows)
    md += segmentation_rows(segmentation, figure)
    return md + [""]


def temporal_pair_rows(results: dict) -> list[str]:
    """Each temporal DiFF against the two-frame DiFF and against its own track start
    (predicted labels), as EPE3D ratios with their paired intervals over test subjects:
    what the window and the flow network each add."""
    per_sample = {name: r["per_sample"] for name, r in results.items()}
    rows = []
    for name in (n for n in per_sample if n.startswith("DiFF-T") and "oracle" not in n):
        model = name.split(ODE_END_WORDS)[0]  # an eval-only row's track is its source's
        track = "part track with predicted labels (no flow network), " + model[len("DiFF-T, ") :]
        for other, words in (("DiFF", "the two-frame DiFF"), (track, "its own track start")):
            if other in per_sample:
                r = paired_against(per_sample, name, other, ratio=True)
                rows.append([name, words, f"{r['value']:.2f} [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]"])
    if not rows:
        return []
    return table(["Model", "against", "EPE3D ratio [paired 95 % interval]"], rows) + [""]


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
        *temporal_rows(honest, intervals, res.get("segmentation") or {}, figures["seg"], temporal_pair_rows(results)),
        *(window_rows(res["track_windows"]) if res.get("track_windows") else []),
        *history_rows(res.get("per_pair")),
        *(end_time_rows(res["ode_end_times"]) if res.get("ode_end_times") else []),
        oracle_sentence(aggregates),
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
