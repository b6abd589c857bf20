"""The report of ``pipelines.fidelity.trained``, from its results.json alone."""

from __future__ import annotations

import json
from pathlib import Path

from mmflow_data.files import atomic_write
from mmflow_data.markdown import table


def _ratio(d: dict) -> str:
    return f"{d['ratio_to_prior']:.3f} [{d['ratio_ci95'][0]:.3f}, {d['ratio_ci95'][1]:.3f}]"


def write_trained_report(out: Path, results: dict | None = None) -> Path:
    """report.md beside ``out/results.json`` (or from its content ``results``)."""
    res = results if results is not None else json.loads((Path(out) / "results.json").read_text())
    a, b, ab = res["runs"]["a"], res["runs"]["b"], res["a_over_b_vs_truth"]
    rows = [
        [
            f"DiFF trained on {run['rules']}",
            f"{run['annotation']['diff_epe3d_mm']:.2f}",
            _ratio(run["annotation"]),
            f"{run['truth']['diff_epe3d_mm']:.2f}",
            _ratio(run["truth"]),
        ]
        for run in (a, b)
    ]
    lines = [
        "# A model trained on each ground truth, against the true motion",
        "",
        "Made by "
        + "; ".join(f"`{c}`" for c in res["commands"])
        + f"; scored by `python -m pipelines.fidelity.trained "
        f"{res['trained_on']['a']} {res['trained_on']['b']}` at commit {res['machine']['git_commit']} "
        f"({res['machine']['device']}). The same {res['pairs']} test pairs of {res['subjects']} unseen subjects, "
        "the same returns and the same synthetic truth for both; ratios to the measured Doppler prior on the same "
        "pairs, paired 95 % intervals over the test subjects:",
        "",
        *table(["model", "EPE3D vs its annotation (mm)", "÷ prior", "EPE3D vs truth (mm)", "÷ prior (vs truth)"], rows),
        "",
        f"Against the truth, the first is {ab['value']:.3f}× the second's EPE3D on the same pairs, paired interval "
        f"[{ab['ci95'][0]:.3f}, {ab['ci95'][1]:.3f}].",
        "",
    ]
    return atomic_write(Path(out) / "report.md", "\n".join(lines))
