"""The fidelity recipe's report, from its results.json alone."""

from __future__ import annotations

import json
from pathlib import Path

from mmflow_data.files import atomic_write
from pipelines.benchmark.render_groundtruth import groundtruth_rows


def write_fidelity_report(out: Path, results: dict | None = None) -> Path:
    """report.md from ``out/results.json`` (or its content ``results``) alone."""
    res = results if results is not None else json.loads((Path(out) / "results.json").read_text())
    of, info = res["fidelity_of"], res["machine"]
    head = [
        "# Ground-truth fidelity on the benchmark's synthetic root",
        "",
        f"`{res['command']}` at commit {info['git_commit']} in {res['seconds'] / 60:.0f} min ({info['device']}); "
        f"the benchmark's root (seed {of['root']['seed']}, {of['root']['train_subjects']} train subjects), "
        f"{of['pairs']} evenly spaced pairs.",
        "",
    ]
    return atomic_write(Path(out) / "report.md", "\n".join(head + groundtruth_rows(res, {})[2:]) + "\n")
