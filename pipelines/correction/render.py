"""The correction recipe's report, from its results.json alone."""

from __future__ import annotations

from pathlib import Path

from mmflow_data.markdown import table
from pipelines.report_blocks import write_recipe_report

#: The table's columns: (results field, heading, format).
CORRECTION_COLUMNS = (
    ("epe3d_start_mm", "start EPE3D (mm)", "{:.2f}"),
    ("epe3d_end_mm", "end EPE3D (mm)", "{:.2f}"),
    ("alpha", "error removed along it (alpha)", "{:.2f}"),
    ("size", "correction size ÷ start error", "{:.2f}"),
    ("best_scale", "best scale of the correction", "{:.2f}"),
    ("radial_share", "radial share of the start's error", "{:.2f}"),
    ("alpha_radial", "alpha, radial", "{:.2f}"),
    ("alpha_tangential", "alpha, tangential", "{:.2f}"),
    ("points_improved", "points improved", "{:.0%}"),
)


def correction_table(corrections: dict) -> list[str]:
    """One row per run: its start and end EPE3D and the pooled correction ratios ('–' where undefined)."""
    rows = [
        [name, *("–" if c.get(field) is None else fmt.format(c[field]) for field, _, fmt in CORRECTION_COLUMNS)]
        for name, c in corrections.items()
    ]
    return table(["run", *(head for _, head, _ in CORRECTION_COLUMNS)], rows)


def write_correction_report(out: Path, results: dict | None = None) -> Path:
    """report.md from ``out/results.json`` (or its content ``results``) alone."""

    def scope(res: dict) -> str:
        of = res["correction_of"]
        pairs = {c["pairs"] for c in res["corrections"].values()}
        return f"the `{of['split']}` split of `{of['shards']}`, {'/'.join(map(str, sorted(pairs)))} pairs per run."

    def body(res: dict) -> list[str]:
        return [
            "Each run's correction d = S_end - S_0 against its start's error e = F - S_0 (F the annotated flow), "
            "pooled over the points of every pair: alpha = sum d.e / sum |e|^2, the size sqrt(sum |d|^2 / sum "
            "|e|^2), the best scale sum d.e / sum |d|^2 (1: sized right), and alpha about each point's line of "
            "sight (`diff_model/evaluation/correction.py`). alpha / size is the cosine between the correction and "
            "the error.",
            "",
            *correction_table(res["corrections"]),
        ]

    return write_recipe_report(out, results, "What the flow network does to its track start", scope, body)
