"""The part-track recipe's report, from its results.json alone."""

from __future__ import annotations

from pathlib import Path

from pipelines.benchmark.render_temporal import end_time_rows, rigid_track_rows, twin_rows, window_rows
from pipelines.report_blocks import write_recipe_report


def write_tracks_report(out: Path, results: dict | None = None) -> Path:
    """report.md from ``out/results.json`` (or its content ``results``) alone."""

    def scope(res: dict) -> str:
        of = res["tracks_of"]
        return (
            f"the benchmark's root (seed {of['root']['seed']}), ground truth: flow {of['flow_rule']}, labels "
            f"{of['label_rule']}. No model is trained: every row reads the annotation's part labels (an oracle)."
        )

    def body(res: dict) -> list[str]:
        rows = window_rows(res["track_windows"]) + rigid_track_rows(res["rigid_track"])
        if res.get("run_end_times"):
            rows += end_time_rows(res["run_end_times"], "Each run is named by its `--run` argument.")
            rows += twin_rows(res.get("run_twins", []))
        return rows

    title = "The hand-built part tracks on the benchmark's synthetic root"
    return write_recipe_report(out, results, title, scope, body)
