"""Plots and Markdown blocks shared by the pipelines' reports (rendered by ``pipelines.report``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mmflow_data.files import atomic_write
from mmflow_data.markdown import table
from mmflow_data.plotting import pyplot, save_figure


def log_axes(ax, xlabel: str, ylabel: str, log: str = "x") -> None:
    """Labels, a log scale on ``log`` ('x' or 'y'), a light grid and a small legend."""
    (ax.set_xscale if log == "x" else ax.set_yscale)("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)


def cumulative_epe_plot(results: dict, out_png: Path, title: str = "Cumulative per-sample EPE3D") -> Path:
    """Share of samples (%) whose EPE3D is below x, per method (the paper's Fig. 4)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for name, r in results.items():
        e = np.sort([m["epe3d_mm"] for m in r["per_sample"]])
        ax.plot(e, np.arange(1, len(e) + 1) / len(e) * 100, label=name, lw=1.8)
    log_axes(ax, "per-sample EPE3D (mm)", "samples (%)")
    ax.set_title(title)
    return save_figure(fig, out_png, 100)


def error_colour_limit_mm(gt: np.ndarray, preds: dict) -> float:
    """The one upper limit (mm) of every error panel's colour scale: the largest error of
    any prediction, so that equal colours mean equal errors across panels."""
    errs = [np.linalg.norm(np.asarray(f) - gt, axis=1) * 1000 for f in preds.values()]
    return max([float(e.max()) for e in errs if len(e)] + [1e-3])


def prediction_plot(sample: dict, preds: dict, out_png: Path, spread: tuple[str, np.ndarray] | None = None) -> Path:
    """Front view of one pair: ground-truth flow and each prediction, the predictions'
    errors on one shared colour scale; ``spread`` (name, radius (N,) m) adds a panel of
    a sampled model's per-point spread on the same scale."""
    plt = pyplot()
    p = np.asarray(sample["pc1"])
    gt = np.asarray(sample["flow"])
    n = 1 + len(preds) + (spread is not None)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 5), squeeze=False)
    panels = [("ground truth", gt)] + list(preds.items())
    vmax = error_colour_limit_mm(gt, preds)
    for ax, (name, f) in zip(axes[0], panels):
        err = np.linalg.norm(f - gt, axis=1) * 1000
        truth = name == "ground truth"
        sc = ax.scatter(
            p[:, 0],
            p[:, 2],
            c=np.linalg.norm(gt, axis=1) * 1000 if truth else err,
            s=8,
            cmap="viridis",
            vmin=None if truth else 0.0,
            vmax=None if truth else vmax,
        )
        ax.quiver(p[:, 0], p[:, 2], f[:, 0], f[:, 2], angles="xy", scale_units="xy", scale=0.2, width=0.002, alpha=0.7)
        ax.set_aspect("equal")
        label = "|flow| mm" if truth else f"error mm (mean {err.mean():.1f}; scale shared)"
        ax.set_title(f"{name}\n{label}", fontsize=9)
        fig.colorbar(sc, ax=ax, shrink=0.6)
    if spread is not None:
        ax, radius_mm = axes[0][-1], np.asarray(spread[1]) * 1000
        sc = ax.scatter(p[:, 0], p[:, 2], c=radius_mm, s=8, cmap="viridis", vmin=0.0, vmax=vmax)
        ax.set_aspect("equal")
        ax.set_title(f"{spread[0]}\nspread radius mm (median {np.median(radius_mm):.2f}; scale shared)", fontsize=9)
        fig.colorbar(sc, ax=ax, shrink=0.6)
    fig.suptitle(f"{sample['sequence']} pair ({sample['k']}, {sample['k'] + 1}), front view X-Z, arrows ×5")
    return save_figure(fig, out_png, 90)


def steps_plot(sweep: dict, out_png: Path) -> Path:
    """EPE3D and time per sample against ODE steps (the paper's Fig. 5)."""
    plt = pyplot()
    steps = sorted(int(s) for s in sweep)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(steps, [sweep[str(s)]["epe3d_mm"] for s in steps], "o-", color="tab:blue")
    ax.set_xlabel("ODE steps")
    ax.set_ylabel("EPE3D (mm)", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(steps, [sweep[str(s)]["time_ms"] for s in steps], "s--", color="tab:red")
    ax2.set_ylabel("time per sample (ms)", color="tab:red")
    ax.set_xscale("log")
    ax.set_xticks(steps, [str(s) for s in steps])
    return save_figure(fig, out_png, 100)


def results_from_columns(res: dict) -> dict:
    """``evaluate``'s results (name -> aggregate and per-sample rows) back from a
    results.json's aggregates and per-pair columns (``per_pair_columns``)."""
    pairs, columns = res["per_pair"]["pairs"], res["per_pair"]["methods"]
    return {
        name: {
            "aggregate": agg,
            "per_sample": [
                {"sequence": q, "k": k, **{m: columns[name][m][i] for m in columns[name]}}
                for i, (q, k) in enumerate(pairs)
            ],
        }
        for name, agg in res["methods"].items()
    }


def write_json(path: Path, obj) -> Path:
    """``obj`` as indented JSON, written atomically."""
    return atomic_write(path, json.dumps(obj, indent=1, default=str))


def write_recipe_report(out: Path, results: dict | None, title: str, scope, body) -> Path:
    """A recipe's report.md from its ``out/results.json`` (or its content ``results``)
    alone: the title, the line that made it (command, commit, minutes, device) ending in
    ``scope(res)``, then the lines ``body(res)``."""
    res = results if results is not None else json.loads((Path(out) / "results.json").read_text())
    info = res["machine"]
    made = f"`{res['command']}` at commit {info['git_commit']} in {res['seconds'] / 60:.0f} min ({info['device']}); "
    return atomic_write(
        Path(out) / "report.md", "\n".join([f"# {title}", "", made + scope(res), "", *body(res)]) + "\n"
    )


def write_results(out: Path, results: dict, write_report, publish: Path | None) -> Path:
    """A recipe's ``out/results.json`` and its report (``write_report(out, results)``), both
    copied into ``publish`` where given; the report's path."""
    atomic_write(out / "results.json", results)
    report = write_report(out, results)
    if publish:
        publish.mkdir(parents=True, exist_ok=True)
        for f in (out / "results.json", report):
            atomic_write(publish / f.name, f.read_bytes())
    return report


def verdict(aggregates: dict, model: str = "DiFF") -> str:
    """One sentence: does ``model`` beat every other honest row on EPE3D (rows whose name
    starts with the model's, its ablations, and oracle rows are not competitors)."""
    others = {k: v for k, v in aggregates.items() if not k.startswith(model) and "oracle" not in k}
    best_epe, best = min((v["epe3d_mm"], k) for k, v in others.items())
    epe = aggregates[model]["epe3d_mm"]
    if epe < best_epe:
        return (
            f"{model} beats every baseline on EPE3D: {epe:.2f} mm against {best_epe:.2f} mm for `{best}`, "
            "the best of the others."
        )
    return f"**{model} does not beat every baseline here**: {epe:.2f} mm against {best_epe:.2f} mm for `{best}`."


def against_spread(diff_mm: float, spread_mm: float) -> str:
    """'better', 'worse' or 'within': a difference in EPE3D (negative: lower error) judged
    against a seed-to-seed spread (max - min over seeds)."""
    if abs(diff_mm) <= spread_mm:
        return "within"
    return "better" if diff_mm < 0 else "worse"


def against_prior(aggregates: dict, model: str = "DiFF", prior: str = "doppler", intervals: dict | None = None) -> str:
    """One sentence: the model's EPE3D as a ratio of the measured Doppler prior's, and its
    Acc3D Strict beside the prior's; with ``intervals``, the paired 95 % interval of the
    ratio over the test subjects and their number."""
    m, p = aggregates[model], aggregates[prior]
    strict = (
        "above"
        if m["acc3d_strict"] > p["acc3d_strict"]
        else "equal to"
        if m["acc3d_strict"] == p["acc3d_strict"]
        else "**below**"
    )
    within = ""
    if intervals and "ratio_to_prior" in intervals["methods"].get(model, {}):
        lo, hi = intervals["methods"][model]["ratio_to_prior"]["ci95"]
        within = f", 95 % interval [{lo:.2f}, {hi:.2f}] over {intervals['subjects']} test subjects"
    return (
        f"{model} / Doppler prior on EPE3D: **{m['epe3d_mm'] / p['epe3d_mm']:.2f}**{within} ({m['epe3d_mm']:.2f} "
        f"against {p['epe3d_mm']:.2f} mm). {model}'s Acc3D Strict, {m['acc3d_strict']:.2f} %, is {strict} the "
        f"prior's ({p['acc3d_strict']:.2f} %)."
    )


def scale_words(scale: float | dict) -> str:
    """An output scale as the report prints it: 'value [lo, hi]', or the bare value of a
    results.json written before the scale carried its interval."""
    return ci(scale) if isinstance(scale, dict) else f"{scale:.2f}"


def ci(entry: dict, digits: int = 2, key: str = "mean") -> str:
    """'value [lo, hi]' of an interval entry ({mean or value, ci95})."""
    v = entry.get(key, entry.get("value"))
    lo, hi = entry["ci95"]
    return f"{v:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def interval_rows(intervals: dict, names=None) -> list[str]:
    """Each method's EPE3D, Acc3D Strict and paired comparisons with the prior, with 95 %
    intervals over test subjects (whole subjects resampled)."""
    md = [
        f"95 % intervals over the {intervals['subjects']} test subjects ({intervals['pairs']} pairs; whole subjects "
        f"resampled, {intervals['resamples']} resamples, seed {intervals['seed']}). The comparisons with the "
        "measured Doppler prior are paired: the same resampled subjects for both, so they are tighter than the two "
        "separate intervals.",
        "",
    ]
    rows = []
    for name, e in intervals["methods"].items():
        if names is not None and name not in names:
            continue
        paired = (
            [ci(e["ratio_to_prior"]), ci(e["epe_minus_prior_mm"]), ci(e["strict_minus_prior"])]
            if "ratio_to_prior" in e
            else ["–", "–", "–"]
        )
        rows.append([name, ci(e["epe3d_mm"]), ci(e["acc3d_strict"]), *paired])
    header = [
        "Model",
        "EPE3D (mm)",
        "Acc3D Strict (%)",
        "EPE3D ÷ prior",
        "EPE3D − prior (mm)",
        "Strict − prior (points)",
    ]
    return md + table(header, rows)


def per_subject_rows(subjects: list[dict], methods=None) -> list[str]:
    """Each test subject: pairs, the prior's EPE3D, prior ÷ zero flow (how much of the
    subject's motion the line of sight sees: low is radial), and each method's ratio."""
    if not subjects or "ratio_to_prior" not in subjects[0]:
        return []
    names = [n for n in subjects[0]["ratio_to_prior"] if methods is None or n in methods]
    zero = "prior_over_zero" in subjects[0]
    header = [
        "subject",
        "pairs",
        "prior EPE3D (mm)",
        *(["prior ÷ zero"] if zero else []),
        *(f"{n} ÷ prior" for n in names),
    ]
    rows = [
        [r["subject"], r["pairs"], f"{r['prior_epe3d_mm']:.2f}"]
        + ([f"{r['prior_over_zero']:.2f}"] if zero else [])
        + [f"{r['ratio_to_prior'][n]:.2f}" for n in names]
        for r in subjects
    ]
    return table(header, rows)


def plateau_epoch(curve: list[dict]) -> int | None:
    """The first epoch from which on, at every later epoch too, the rest of training
    lowered validation EPE3D by no more than its paired interval over validation subjects
    (the interval of the gain holds 0), so that a lucky dip early on does not count; None
    when only the last epoch qualifies (the curve was still falling)."""
    plateau = None
    for row in curve[:-1]:
        if row["final_gain_mm"]["ci95"][0] <= 0.0:
            plateau = plateau or row["epoch"]
        else:
            plateau = None
    return plateau


def curve_rows(name: str, curve: list[dict], config: dict | None = None) -> list[str]:
    """The validation ratio per epoch, what the remaining epochs still gained, and what
    that says of the training length (``config``: the run's training config, whose
    ``epochs`` and ``stop_when_flat`` say why it stopped where it did)."""
    if not curve:
        return []
    md = [
        f"{name} on the validation subjects after every epoch (ratio to the measured Doppler prior on the same "
        "pairs, and how much lower the last epoch's EPE3D is, each with its 95 % interval over validation "
        "subjects):",
        "",
    ]
    md += table(
        ["epoch", "EPE3D ÷ prior", "this − last epoch (mm)"],
        [[r["epoch"], ci(r["ratio_to_prior"]), ci(r["final_gain_mm"])] for r in curve],
    )
    return md + ["", curve_verdict(curve, config or {})]


def flat_window_words(patience: int, window: int) -> str:
    """How the flat test (``intervals.flattened``) averages epochs, in words ('' for one
    epoch against one)."""
    if window == 1:
        return ""
    return f" (the mean of its last {window} epochs against that of the {window} ending {patience} epochs earlier)"


def curve_verdict(curve: list[dict], config: dict) -> str:
    """One sentence on a learning curve: still falling at its end, flat from an epoch on,
    or worse from an epoch on (the gain's interval wholly below 0)."""
    e = plateau_epoch(curve)
    last = curve[-1]["epoch"]
    if e is None:
        still = (
            f"The last epoch was still lower than epoch {last - 1} beyond its interval: the curve had not "
            "flattened, so longer training may still pay."
        )
        schedule, patience = config.get("epochs"), config.get("stop_when_flat")
        if not schedule or not patience or last >= schedule:
            return still
        w = config.get("flat_window", 1)
        compared = (
            f"epoch {last} against epoch {last - patience}"
            if w == 1
            else f"the mean of epochs {last - w + 1}-{last} against that of epochs {last - patience - w + 1}-"
            f"{last - patience}"
        )
        return (
            f"The run stopped after epoch {last} of up to {schedule}: its last {patience} epochs together did not "
            f"lower the validation EPE3D beyond the interval ({compared}). {still} "
            "A gain of one epoch or two is smaller than the validation subjects' spread resolves here, so the rule "
            "stopped a curve that was still falling."
        )
    g = next(r for r in curve if r["epoch"] == e)["final_gain_mm"]
    lo, hi = g["ci95"]
    if hi < 0.0:
        return (
            f"From epoch {e} on, the remaining {last - e} epoch(s) raised the validation EPE3D by "
            f"{-g['value']:.2f} [{-hi:.2f}, {-lo:.2f}] mm, an interval above 0: training past epoch {e} made it worse "
            "beyond the validation subjects' spread."
        )
    flat = (
        f"From epoch {e} on, the remaining {last - e} epoch(s) lowered the validation EPE3D by "
        f"{ci(g)} mm, an interval that holds 0: training past epoch {e} of the {last} it ran did not "
        "pay beyond the validation subjects' spread."
    )
    if config.get("epochs") and last >= config["epochs"]:
        flat += (
            f" The learning rate falls along a cosine to 0 at epoch {config['epochs']}, so a flat end is partly the "
            "schedule's own: whether a longer schedule would end lower is another run, not this curve."
        )
    return flat
