"""The ground truth's fidelity on the benchmark's synthetic root: every flow rule and
label rule against the synthetic truth, on the pairs the benchmark measures it on (its
root by seed, the same evenly spaced pairs), without training anything.

    python -m pipelines.fidelity --out runs/fidelity --publish pipelines/results/fidelity
"""

from __future__ import annotations

import time
from pathlib import Path

import click

from mmflow_data.cli import FLOW_OPTION, LABELS_OPTION
from mmflow_data.errors import GuardedCommand
from mmflow_data.prepare import PrepareConfig
from mmflow_data.stats import fidelity_decomposition, groundtruth_fidelity
from pipelines.benchmark.cli import root_options
from pipelines.benchmark.data import FIDELITY_PAIRS, synthesise_once
from pipelines.benchmark.plan import BenchmarkPlan
from pipelines.measure import machine_info
from pipelines.report_blocks import write_results

from .render import write_fidelity_report


def fidelity_results(raw: Path, cfg: PrepareConfig, pairs: int) -> dict:
    """Both fidelity tables of the raw root ``raw`` under ``cfg``'s rules, as the benchmark's results hold them."""
    return {
        "groundtruth_fidelity": groundtruth_fidelity(raw, cfg, max_pairs=pairs),
        "fidelity_decomposition": fidelity_decomposition(raw, cfg, max_pairs=pairs),
    }


@click.command(cls=GuardedCommand)
@click.option("--out", type=click.Path(path_type=Path), default=Path("runs/fidelity"), show_default=True)
@click.option("--publish", type=click.Path(path_type=Path), default=None, help="Copy results.json and report.md here.")
@click.option("--pairs", type=click.IntRange(min=1), default=FIDELITY_PAIRS, show_default=True)
@FLOW_OPTION
@LABELS_OPTION
@root_options
@click.option("--quiet", is_flag=True, help="No progress bars.")
def main(out: Path, publish: Path | None, pairs: int, flow_rule: str, label_rule: str, quiet: bool, **root) -> None:
    """Measure every flow and label rule of the ground truth against the synthetic truth on
    the benchmark's root (its options; synthesised once into OUT/raw)."""
    plan = BenchmarkPlan(**root, flow_rule=flow_rule, label_rule=label_rule)
    t0 = time.perf_counter()
    synthesise_once(out, out / "raw", out / "shards", plan.synth_config(), progress=not quiet)
    cfg = PrepareConfig(annotate=plan.annotate_config())
    click.echo(f"[fidelity] {pairs} pairs, flow {flow_rule}, labels {label_rule}")
    res = {
        "fidelity_of": {"root": root, "pairs": pairs},
        "command": f"python -m pipelines.fidelity --pairs {pairs} --flow {flow_rule} --labels {label_rule} "
        + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in root.items()),
        "machine": machine_info(),
        **fidelity_results(out / "raw", cfg, pairs),
    }
    res["seconds"] = time.perf_counter() - t0
    click.echo(f"report: {write_results(out, res, write_fidelity_report, publish)}")
