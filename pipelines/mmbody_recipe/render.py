"""The mmBody recipe's report, from its results.json alone."""

from __future__ import annotations

import json
from pathlib import Path

from diff_model.evaluation.metrics import table_ii
from mmflow_data.files import atomic_write

from ..report_blocks import cumulative_epe_plot, interval_rows, results_from_columns
from .plan import MmBodyPlan


def render_mmbody_report(out: Path, results: dict | None = None) -> Path:
    """report.md and its cumulative plot from ``out/results.json`` (or its content
    ``results``) alone: nothing is trained, predicted or scored."""
    res = results if results is not None else json.loads((Path(out) / "results.json").read_text())
    plan, info = MmBodyPlan(**res["mmbody"]["plan"]), res["machine"]
    cum = cumulative_epe_plot(results_from_columns(res), Path(out) / "cumulative_epe.png", "mmBody test split")
    return atomic_write(
        Path(out) / "report.md",
        "\n".join(
            [
                "# DiFF on mmBody (paper protocol)",
                "",
                f"Raw root `{res['mmbody']['raw_root']}`, split `{plan.split}` "
                f"({json.dumps(res['prepare']['splits'])} samples), config `{res['config']['name']}`; test-time "
                f"prior: measured Doppler (C = {plan.fps:g}, sign {plan.doppler_sign:+g}). Device: {info['device']}.",
                "",
                table_ii(res["methods"], "Table II layout"),
                "",
                *interval_rows(res["intervals"]),
                "",
                f"![cumulative EPE3D]({cum.name})",
                "",
            ]
        )
        + "\n",
    )
