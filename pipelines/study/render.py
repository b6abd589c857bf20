"""study.md and its plots from the runs of ``pipelines.study``: a table per factor (mean
over seeds with the seed-to-seed spread, against the Doppler prior on the same pairs),
the validation learning curves, EPE3D against the number of training pairs, and a
one-line conclusion per factor."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from diff_model.evaluation.intervals import paired_difference_interval, paired_ratio_interval, per_subject_table
from mmflow_data.files import atomic_write
from mmflow_data.markdown import table as markdown_table

from ..report_blocks import against_spread, log_axes, per_subject_rows, pyplot, save_figure
from .factors import factors_for, is_temporal
from .plan import VAL_PAIRS


def summarise(runs: list[dict]) -> dict:
    """(factor, setting) -> means over seeds and the spread (max - min) of EPE3D."""
    out: dict = {}
    for r in runs:
        out.setdefault((r["factor"], r["setting"]), []).append(r)
    table = {}
    for key, rs in out.items():
        epe = np.array([r["val_epe3d_mm"] for r in rs])
        table[key] = {
            "seeds": len(rs),
            "epe": float(epe.mean()),
            "spread": float(epe.max() - epe.min()),
            "doppler": float(np.mean([r["doppler_epe3d_mm"] for r in rs])),
            "ratio": float(np.mean([r["ratio_to_doppler"] for r in rs])),
            "strict": float(np.mean([r["val_acc3d_strict"] for r in rs])),
            "doppler_strict": float(np.mean([r["doppler_acc3d_strict"] for r in rs])),
            "p95": float(np.mean([r["val_point_p95_mm"] for r in rs])),
            "p99": float(np.mean([r["val_point_p99_mm"] for r in rs])),
            "train_ratio": float(np.mean([r.get("train_ratio_to_doppler", np.nan) for r in rs])),
            "pairs": rs[0]["train_pairs"],
            "epochs": rs[0]["epochs"],
            "scale": float(np.mean([r["output_scale"] for r in rs])),
        }
        if all("val_seg_accuracy" in r for r in rs):
            table[key]["seg"] = float(np.mean([r["val_seg_accuracy"] for r in rs]))
        if all("val_end_times" in r for r in rs):
            table[key]["end_times"] = {
                e["end_time"]: float(np.mean([r["val_end_times"][i]["ratio_to_doppler"] for r in rs]))
                for i, e in enumerate(rs[0]["val_end_times"])
            }
        table[key].update(seed_mean_per_pair(rs))
    return table


def seed_mean_per_pair(rs: list[dict]) -> dict:
    """The seeds' mean validation EPE3D per pair, when every seed kept it on the same pairs."""
    if not rs or any("val_epe_per_pair" not in r or r["val_pairs"] != rs[0]["val_pairs"] for r in rs):
        return {}

    per_pair = np.mean([r["val_epe_per_pair"] for r in rs], axis=0)
    subjects = [q for q, _ in rs[0]["val_pairs"]]
    return {
        "per_pair": per_pair,
        "pairs_list": rs[0]["val_pairs"],
        "ratio_ci95": paired_ratio_interval(per_pair, rs[0]["doppler_epe_per_pair"], subjects),
    }


def paired_to_default(row: dict, default: dict) -> list[float] | None:
    """The 95 % interval over validation subjects of row - default (mm), pair by pair,
    when both kept their per-pair errors on the same pairs."""
    if "per_pair" not in row or "per_pair" not in default or row["pairs_list"] != default["pairs_list"]:
        return None

    return paired_difference_interval(row["per_pair"], default["per_pair"], [q for q, _ in row["pairs_list"]])


def conclusion(row: dict, default: dict) -> str:
    """Better, worse or within the seed spread of the default, with the numbers. A
    one-seed row is judged by the default's spread when the default has two seeds. Where
    both kept their per-pair errors, the paired interval of the difference over the
    validation subjects is quoted, and better or worse is said only when it agrees."""

    diff = row["epe"] - default["epe"]
    noise = max(row["spread"], default["spread"])
    paired = paired_to_default(row, default)
    interval = (
        "" if paired is None else f", paired interval [{paired[0]:+.2f}, {paired[1]:+.2f}] mm over validation subjects"
    )
    if default["seeds"] < 2:
        return f"{diff:+.2f} mm against the default (one seed: no spread to judge it by{interval})"
    whose = " (one seed; the default's spread)" if row["seeds"] < 2 else ""
    said = against_spread(diff, noise)
    if paired is not None and said != ("worse" if paired[0] > 0 else "better" if paired[1] < 0 else "within"):
        said = "within"  # better or worse only when the seeds and the subjects both say so
    if said == "within":
        where = "the seed spread" if paired is None else "the seed spread or the paired interval"
        return f"within {where} of the default ({diff:+.2f} mm, spread {noise:.2f}{interval}){whose}"
    return f"{said} than the default by {abs(diff):.2f} mm (spread {noise:.2f}{interval}){whose}"


def default_per_subject(runs: list[dict]) -> list[str]:
    """The default's first seed per validation subject: its pairs, the prior's EPE3D and
    the model's ratio to it (the study keeps no zero-flow row, so no prior ÷ zero)."""

    run = next((r for r in runs if r["factor"] == "default" and "val_epe_per_pair" in r), None)
    if run is None:
        return []
    rows = {
        name: [{"sequence": q, "k": k, "epe3d_mm": e} for (q, k), e in zip(run["val_pairs"], errs)]
        for name, errs in (("DiFF", run["val_epe_per_pair"]), ("doppler", run["doppler_epe_per_pair"]))
    }
    return [
        "## The default per validation subject",
        "",
        f"Seed {run['seed']}: which people drive the default's mean (EPE3D ratio to the measured Doppler prior on "
        "each subject's pairs).",
        "",
        *per_subject_rows(per_subject_table(rows)),
        "",
    ]


def segmentation_summary(table: dict) -> list[str]:
    """The part labels' accuracy of every setting with a segmentation head."""
    rows = [f"{setting}: {v['seg']:.1f} %" for (_, setting), v in table.items() if "seg" in v]
    if not rows:
        return []
    return [
        "## Part labels",
        "",
        "Share of frame K's points whose predicted part is the annotation's, on the "
        f"validation pairs (mean over seeds): {'; '.join(rows)}.",
        "",
    ]


def end_time_summary(table: dict) -> list[str]:
    """Each temporal setting's validation ratio to the prior with its sampler stopped at
    each end time (0: its track start alone), and its end (t = 1) over its start."""
    rows = [(setting, v["end_times"]) for (_, setting), v in table.items() if "end_times" in v]
    if not rows:
        return []
    times = sorted(rows[0][1])
    body = [
        [setting, *(f"{e[t]:.3f}" for t in times), f"{e[max(times)] / e[0.0]:.3f}" if 0.0 in e else "–"]
        for setting, e in rows
    ]
    heads = ["setting", *(f"t = {t:g}" + (" (its start)" if t == 0 else "") for t in times), "end ÷ start"]
    return [
        "## Where each run's sampler should stop",
        "",
        f"EPE3D on {VAL_PAIRS} evenly spaced validation pairs as a ratio to the measured Doppler prior, with the "
        "Euler integration stopped at t (mean over seeds): below 1 in the last column, the network run to the "
        "paper's t = 1 adds to its start.",
        "",
        *markdown_table(heads, body),
        "",
    ]


def ratio_text(v: dict) -> str:
    """The ratio to the prior, with its paired interval over validation subjects where kept."""
    if "ratio_ci95" not in v:
        return f"{v['ratio']:.2f}"
    lo, hi = v["ratio_ci95"]
    return f"{v['ratio']:.2f} [{lo:.2f}, {hi:.2f}]"


def data_summary(table: dict) -> list[str]:
    """What the data rows say, from their numbers: the ratio to the prior against the
    number of training pairs, the fit on training pairs beside it, and the ideal radar."""
    default = default_row(table)
    rows = sorted(
        [
            (v["pairs"], v["ratio"], v["train_ratio"], setting)
            for (f, setting), v in table.items()
            if f.startswith("data: ")
        ]
        + [(default["pairs"], default["ratio"], default["train_ratio"], "default")]
    )
    if len(rows) < 2:
        return []
    md = [
        "## What the data rows say",
        "",
        "DiFF / Doppler prior on the shared validation subjects (on its own training pairs in brackets), by "
        "training pairs: "
        + "; ".join(f"{pairs} pairs ({setting}): {r:.2f} ({t:.2f})" for pairs, r, t, setting in rows)
        + ".",
    ]
    ideal = table.get(("radar", "ideal radar (exact hits)"))
    if ideal:
        md.append(
            f"With every ray hit at its exact position and velocity, DiFF is {ideal['ratio']:.2f}x its (exact) "
            f"prior, against {default['ratio']:.2f}x on the binned radar with the same subjects."
        )
    return md + [""]


def curves_plot(runs: list[dict], out_png: Path) -> Path:
    """Validation EPE3D against samples seen, one line per run, one panel per factor."""

    plt = pyplot()
    factors = list(dict.fromkeys(r["factor"] for r in runs))
    cols = 3
    rows = int(np.ceil(len(factors) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.4 * rows), squeeze=False)
    for ax, factor in zip(axes.ravel(), factors):
        for r in (r for r in runs if r["factor"] in (factor, "default")):
            style = "--" if r["factor"] == "default" else "-"
            ax.plot(np.array(r["samples_seen"]) / 1000, r["curve"], style, lw=1.2, label=f"{r['setting']} s{r['seed']}")
        ax.set_title(factor, fontsize=9)
        ax.set_xlabel("samples seen (thousands)", fontsize=8)
        ax.set_ylabel("val EPE3D (mm)", fontsize=8)
        ax.legend(fontsize=6)
    for ax in axes.ravel()[len(factors) :]:
        ax.axis("off")
    return save_figure(fig, out_png, 80)


def scaling_plot(table: dict, out_png: Path) -> Path:
    """Validation EPE3D of DiFF against training pairs, each dataset labelled subjects x
    frames, with the Doppler prior's on the same validation pairs."""

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    rows = sorted(
        (v["pairs"], v["epe"], v["doppler"], s.split(" subjects")[0] + "x" + s.split(" x ")[-1].split()[0])
        for (f, s), v in table.items()
        if f.startswith("data: ")
    )
    default = table.get(("default", "cpu config"))
    if default:
        rows.append((default["pairs"], default["epe"], default["doppler"], "default"))
    if rows:
        x, y, d, names = zip(*sorted(rows))
        ax.plot(x, y, "o", color="C0", label="DiFF (validation)")
        for xi, yi, name in zip(x, y, names):
            ax.annotate(name, (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=7)
        ax.plot(x, d, ":", color="k", label="Doppler prior, same pairs")
    log_axes(ax, "training pairs", "val EPE3D (mm)")
    return save_figure(fig, out_png, 90)


def default_row(table: dict) -> dict:
    """The summary of the study's default (factor 'default')."""
    return next(v for (f, _), v in table.items() if f == "default")


def report_stem(data) -> str:
    """The file stem of a study's report: 'study' for the two-frame study on the calibrated
    radar, 'study_precalibration' for the first study, on the radar before calibration, and
    'study_<config>' for a study over a temporal base config."""

    if is_temporal(data.config):
        return f"study_{data.config}"
    return "study" if data.radar == "calibrated" else "study_precalibration"


def write_study_report(out: Path, runs: list[dict], data, publish: Path | None, commands=()) -> Path:
    """<stem>.md with one table and conclusion per factor, and the plots; with ``publish``,
    copies of them and of study.json (as <stem>.json) there."""
    stem = report_stem(data)
    table = summarise(runs)
    curves = curves_plot(runs, out / f"{stem}_curves.png")
    scaling = scaling_plot(table, out / f"{stem}_scaling.png")
    md = [*_study_intro(data), *_factor_tables(table), *_missing_rows(table, data)]
    if commands:
        md += [
            "## Commands",
            "",
            "The invocations that made these runs, in order (each resumes the one before):",
            "",
            "```",
            *commands,
            "```",
            "",
        ]
    md += data_summary(table)
    md += segmentation_summary(table)
    md += end_time_summary(table)
    md += default_per_subject(runs)
    md += [
        "## Learning curves (validation)",
        "",
        f"![curves]({curves.name})",
        "",
        "## EPE3D against training pairs",
        "",
        f"![scaling]({scaling.name})",
        "",
    ]
    report = atomic_write(out / f"{stem}.md", "\n".join(md) + "\n")
    if publish:
        Path(publish).mkdir(parents=True, exist_ok=True)
        for f in (report, curves, scaling):
            shutil.copy2(f, Path(publish) / f.name)
        shutil.copy2(out / "study.json", Path(publish) / f"{stem}.json")
    return report


def _study_intro(data) -> list[str]:
    """The study's title, the command that makes it and how to read its tables."""
    title = (
        "Temporal model study: what each part of temporal DiFF adds"
        if is_temporal(data.config)
        else "Model study: what holds DiFF back against its Doppler prior"
    )
    return [
        f"# {title}",
        "",
        f"Made by `python -m pipelines.study --config {data.config} --radar {data.radar} "
        f"--train-subjects {data.train_subjects} --frames {data.frames} "
        f"--budget {data.sample_budget}` (seed {data.seed}); every run trains the `{data.config}` config with one "
        "factor "
        f"changed, for {data.sample_budget} training samples, and is scored on the validation split "
        f"({data.val_subjects} unseen subjects; the test split is left to the benchmark). EPE3D is the mean over "
        "seeds, spread is max - min over seeds, ratio is DiFF / the measured Doppler prior on the same pairs "
        "(with its "
        "paired 95 % interval over the validation subjects for runs that kept their per-pair errors); "
        "train ratio is the same on training pairs (how far the model fits what it was trained on); "
        "p95/p99 are per-point errors; scale is mean |prediction| / mean |ground truth|. " + _validation_note(data),
        "",
    ]


def _factor_tables(rows: dict) -> list[str]:
    """One table per factor: its settings' numbers and the conclusion against the default."""
    default = default_row(rows)
    head = ["setting", "seeds", "pairs", "epochs", "EPE3D (mm)", "spread", "Doppler prior", "ratio", "train ratio"]
    head += ["Strict % (prior)", "p95 / p99 (mm)", "scale", "conclusion"]
    md = []
    for factor in dict.fromkeys(f for f, _ in rows):
        body = [
            [setting, v["seeds"], v["pairs"], v["epochs"], f"{v['epe']:.2f}", f"{v['spread']:.2f}"]
            + [f"{v['doppler']:.2f}", ratio_text(v), f"{v['train_ratio']:.2f}"]
            + [f"{v['strict']:.2f} ({v['doppler_strict']:.2f})", f"{v['p95']:.1f} / {v['p99']:.1f}"]
            + [f"{v['scale']:.2f}", "the default" if f == "default" else conclusion(v, default)]
            for (f, setting), v in rows.items()
            if f == factor
        ]
        md += [f"## {factor}", "", *markdown_table(head, body), ""]
    return md


def _missing_rows(table: dict, data) -> list[str]:
    """The settings of the study's factors that have no run yet."""
    missing = [
        f"{f}: {label}"
        for f, settings in factors_for(data.config).items()
        for label, *_ in settings
        if (f, label) not in table
    ]
    if not missing:
        return []
    return [
        "## Not run yet",
        "",
        "The study is resumable; these settings have no run in this report: " + "; ".join(missing) + ".",
        "",
    ]


def _validation_note(data) -> str:
    """How far the rows of different datasets compare."""

    if is_temporal(data.config):
        return (
            f"Every run trains on the same data and is scored on the same {data.val_subjects} validation "
            f"subjects ({data.val_frames} frames each), with the window the run's own config reads."
        )
    if getattr(data, "val_frames", None):
        return (
            f"Every dataset shares the same {data.val_subjects} validation subjects ({data.val_frames} frames "
            "each), so the 'data: ...' rows compare directly with the default; the 'radar' row is scored on the "
            "ideal-radar copy of those subjects: compare its ratio to its own prior."
        )
    return (
        "Settings of the factors 'data: ...' and 'radar' are scored on their own dataset's validation subjects: "
        "compare their ratio to the prior, not their EPE3D, with the default (their conclusion column compares "
        "EPE3D and says little)."
    )
