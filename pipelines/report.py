"""Rebuild a report from its results file alone: nothing is trained, predicted or scored.

    python -m pipelines.report pipelines/results/results.json
    python -m pipelines.report pipelines/results/study.json

A benchmark's, the demo's or the mmBody recipe's ``results.json`` (its per-pair columns give back every
method's rows) rebuilds ``report.md`` and its plots beside it; a study's JSON (``study.json`` or a
published ``study_<config>.json``) rebuilds its ``<stem>.md`` and plots beside it.
"""

from __future__ import annotations

import json
from pathlib import Path

import click

from mmflow_data.errors import GuardedCommand, UserError

from .benchmark.render import render_from_results
from .correction.render import write_correction_report
from .demo.render import render_demo_report
from .fidelity.render import write_fidelity_report
from .fidelity.render_trained import write_trained_report
from .mmbody_recipe.render import render_mmbody_report
from .study.plan import StudyData
from .study.render import write_study_report
from .tracks.render import write_tracks_report

#: What a results file is, from the keys only its kind writes.
KINDS = {
    "benchmark": ("per_pair", "ode_steps", "methods"),
    "demo": ("per_pair", "demo", "methods"),
    "mmbody": ("per_pair", "mmbody", "methods"),
    "study": ("runs", "data"),
    "fidelity": ("fidelity_of", "groundtruth_fidelity", "fidelity_decomposition"),
    "trained": ("trained_on", "runs", "a_over_b_vs_truth"),
    "tracks": ("tracks_of", "track_windows", "rigid_track"),
    "correction": ("correction_of", "corrections"),
}


def results_kind(res: dict, path: Path) -> str:
    """'benchmark' or 'study' (``KINDS``); UserError naming the file otherwise."""
    for kind, keys in KINDS.items():
        if isinstance(res, dict) and all(k in res for k in keys):
            return kind
    raise UserError(
        f"{path}: not a results.json of the benchmark, the demo, a recipe (mmBody, fidelity, tracks, correction), "
        "nor a study JSON (a benchmark written before its per-pair columns were kept cannot be rebuilt; rerun it)"
    )


def render(path: Path) -> Path:
    """The report rebuilt beside ``path`` from it; its path."""
    path = Path(path)
    try:
        res = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: cannot read it as JSON ({str(exc)[:80]})") from None
    kind = results_kind(res, path)
    if kind == "study":
        return write_study_report(path.parent, res["runs"], StudyData(**res["data"]), None, res.get("commands", []))
    return RENDERERS[kind](path.parent, results=res)


#: The report writer of each results kind but the study's, ``writer(folder, results=...)``.
RENDERERS = {
    "benchmark": render_from_results,
    "demo": render_demo_report,
    "mmbody": render_mmbody_report,
    "fidelity": write_fidelity_report,
    "trained": write_trained_report,
    "tracks": write_tracks_report,
    "correction": write_correction_report,
}


@click.command(cls=GuardedCommand, context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("results", type=click.Path(exists=True, dir_okay=False, path_type=Path))
def main(results):
    """Rebuild the report beside RESULTS: a results.json of a benchmark, the demo or a
    recipe (mmBody, fidelity, tracks, correction), or a study's JSON."""
    click.echo(f"report: {render(results)}")


if __name__ == "__main__":
    main()
