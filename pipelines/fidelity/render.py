"""The fidelity recipe's report, from its results.json alone."""

from __future__ import annotations

from pathlib import Path

from pipelines.benchmark.render_groundtruth import groundtruth_rows
from pipelines.report_blocks import write_recipe_report


def write_fidelity_report(out: Path, results: dict | None = None) -> Path:
    """report.md from ``out/results.json`` (or its content ``results``) alone."""

    def scope(res: dict) -> str:
        of = res["fidelity_of"]
        return (
            f"the benchmark's root (seed {of['root']['seed']}, {of['root']['train_subjects']} train subjects), "
            f"{of['pairs']} evenly spaced pairs."
        )

    title = "Ground-truth fidelity on the benchmark's synthetic root"
    return write_recipe_report(out, results, title, scope, lambda res: groundtruth_rows(res, {})[2:])
