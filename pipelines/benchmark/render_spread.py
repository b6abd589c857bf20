"""The benchmark report's section on DiFF's spread over several starts: the K-sample
mean's error and the spread's calibration."""

from __future__ import annotations

from pathlib import Path

from diff_model.evaluation.uncertainty import reliability_plot as plot
from mmflow_data.markdown import table

from ..report_blocks import ci


def reliability_plot(study: dict, out_png: Path) -> Path:
    """Observed against nominal coverage of the spread's balls, raw and calibrated."""

    k_max = f"K={max(study['samples'])}"
    curves = {
        label: study["rows"][name]["uncertainty"]["reliability"]
        for name, label in ((k_max, "raw spread"), ("calibrated", f"x {study['val_scale']:.2f} (fitted on validation)"))
    }
    return plot(curves, out_png, "observed coverage, test subjects")


def spread_rows(study: dict, plot_name: str) -> list[str]:
    """The report's section, from ``spread_study``'s dict alone."""
    rows = study["rows"]
    one = rows["K=1"]["epe3d_mm"]
    k_max = f"K={max(study['samples'])}"
    md = [
        "## DiFF's spread over several starts",
        "",
        f"Each pair run from K noisy starts S_0 = prior + N(0, σ²), σ = {study['sigma_m'] * 1000:.0f} mm (the "
        "training noise), the prediction their mean, on "
        f"{study['pairs']} test pairs evenly spaced (and as many validation pairs for the scale)"
        + (
            "; each ratio to one sample with its paired 95 % interval over the test subjects:"
            if any("ratio_to_one" in r for r in rows.values())
            else ":"
        ),
        "",
    ]
    means = []
    for k in study["samples"]:
        r = rows[f"K={k}"]
        label = "1 (the prior itself, no noise: the default)" if k == 1 else str(k)
        # reports before the paired interval was kept show the bare ratio
        ratio = ci(r["ratio_to_one"], 3) if "ratio_to_one" in r else f"{r['epe3d_mm'] / one:.3f}"
        means.append([label, f"{r['epe3d_mm']:.2f}", ratio, f"{r['time_ms']:.0f}"])
    md += table(["starts", "EPE3D of the mean (mm)", "÷ one sample", "time (ms per pair)"], means) + [""]
    spreads = []
    for name, label in ((k_max, "raw"), ("calibrated", f"× {study['val_scale']:.2f}, fitted on validation")):
        u = rows[name]["uncertainty"]
        c1, c2 = u["coverage"]["1sigma"], u["coverage"]["2sigma"]
        auroc = "–" if u["auroc_strict_failure"] is None else f"{u['auroc_strict_failure']:.2f}"
        spreads.append(
            [label, f"{u['radius_median_mm'] * u['scale']:.3f}"]
            + [f"{c['observed'] * 100:.1f} % ({c['nominal'] * 100:.1f} %)" for c in (c1, c2)]
            + [f"{auroc} ({u['strict_failures']} points)"]
        )
    header = ["spread at " + k_max.replace("K=", "K = "), "median radius (mm)", "within 1σ (nominal)"]
    md += table(header + ["within 2σ (nominal)", "AUROC, Acc3D Strict failures"], spreads)
    raw = rows[k_max]["uncertainty"]["coverage"]["2sigma"]
    if raw["observed"] < raw["nominal"] - 0.1:
        md += [
            "",
            f"The raw spread is too small to be calibrated: only {raw['observed'] * 100:.1f} % of true flows lie "
            f"within its 2σ ball against {raw['nominal'] * 100:.1f} % nominal. The learned field pulls the starts "
            "together. Multiply it by the factor fitted on the validation subjects (`diff-model eval --samples K "
            "--split val` prints it; `--spread-scale` applies it).",
        ]
    return md + ["", f"![reliability]({plot_name})", ""]
