"""The part-track recipe's report, from its results.json alone."""

from __future__ import annotations

import json
from pathlib import Path

from mmflow_data.files import atomic_write
from pipelines.benchmark.render_temporal import end_time_rows, rigid_track_rows, window_rows


def write_tracks_report(out: Path, results: dict | None = None) -> Path:
    """report.md from ``out/results.json`` (or its content ``results``) alone."""
    res = results if results is not None else json.loads((Path(out) / "results.json").read_text())
    of, info = res["tracks_of"], res["machine"]
    head = [
        "# The hand-built part tracks on the benchmark's synthetic root",
        "",
        f"`{res['command']}` at commit {info['git_commit']} in {res['seconds'] / 60:.0f} min ({info['device']}); "
        f"the benchmark's root (seed {of['root']['seed']}), ground truth: flow {of['flow_rule']}, labels "
        f"{of['label_rule']}. No model is trained: every row reads the annotation's part labels (an oracle).",
        "",
    ]
    body = window_rows(res["track_windows"]) + rigid_track_rows(res["rigid_track"])
    if res.get("run_end_times"):
        body += end_time_rows(res["run_end_times"], "Each run is named by its `--run` argument.")
    return atomic_write(Path(out) / "report.md", "\n".join(head + body) + "\n")
