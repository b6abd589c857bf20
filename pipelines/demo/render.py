"""The demo's report, from its results.json alone: nothing is trained, predicted or scored."""

from __future__ import annotations

import json
from pathlib import Path

from diff_model.config import from_dict
from diff_model.evaluation.metrics import table_ii
from mmflow_data.files import atomic_write
from mmflow_data.markdown import table
from mmflow_data.synth.write import VAL_SCENE

from ..report_blocks import (
    against_prior,
    ci,
    cumulative_epe_plot,
    curve_rows,
    interval_rows,
    per_subject_rows,
    results_from_columns,
    verdict,
)
from .plan import DemoPlan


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
