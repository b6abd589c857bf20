"""Which model the demo trains, by measurement: every candidate (a config and its epochs)
runs the whole demo on the same data (``DemoPlan`` with only those two changed: same
subjects, same seed, same test pairs), and is timed and scored. A candidate replaces the
first (the two-frame DiFF) only if its whole demo fits DEMO_BUDGET_S and its EPE3D is below
the first's on the same test pairs with the paired 95 % interval of the ratio below 1; the
first such candidate in order is chosen.

    python -m pipelines.demo.choice --out runs/demo_choice --publish pipelines/results

writes OUT/demo_choice.json (and a copy under --publish); the demo copies the published
file into its results.json, and its report says which model it trains and why.
"""

from __future__ import annotations

import json
import shlex
import sys
from dataclasses import asdict, replace
from pathlib import Path

import click

from diff_model.evaluation.intervals import paired_ratio_interval
from mmflow_data.errors import GuardedCommand, UserError
from mmflow_data.files import atomic_write

from ..measure import machine_info
from ..report_blocks import write_json
from .plan import CHOICE_FIELDS, DEMO_CHOICE, PLAN, DemoPlan
from .run import run_demo

#: The (config, epochs) compared, the paper's two-frame DiFF first; then causal DiFF-T on the
#: same schedule, and on a shorter one, since its epochs cost more: its whole demo took 406 s
#: at 6 epochs against DiFF's 259 s (pipelines/results/demo_choice.json, 2 cores, nothing else running).
CANDIDATES = (("cpu", 6), ("cpu-t-causal", 6), ("cpu-t-causal", 4))
#: The demo's time budget on 2 CPU cores (s): the Quickstart's "about 5 minutes".
DEMO_BUDGET_S = 300.0


def candidate_row(res: dict) -> dict:
    """One candidate's numbers from its demo's results.json."""
    name = res["demo"]["model"]
    ratio = res["intervals"]["methods"][name]["ratio_to_prior"]
    return {
        "config": res["config"]["name"],
        "epochs": res["demo"]["plan"]["epochs"],
        "model": name,
        "seconds": res["demo"]["seconds"],
        "epe3d_mm": res["methods"][name]["epe3d_mm"],
        "acc3d_strict": res["methods"][name]["acc3d_strict"],
        "prior_epe3d_mm": res["methods"]["doppler"]["epe3d_mm"],
        "ratio_to_prior": ratio,
    }


def paired_against_first(results: list[dict]) -> list[dict | None]:
    """Each candidate's EPE3D over the first's on the same test pairs, with the paired 95 %
    interval over test subjects (None for the first)."""
    base = results[0]
    pairs = base["per_pair"]["pairs"]
    base_epe = base["per_pair"]["methods"][base["demo"]["model"]]["epe3d_mm"]
    subjects = [q for q, _ in pairs]
    out: list[dict | None] = [None]
    for res in results[1:]:
        if res["per_pair"]["pairs"] != pairs:
            raise UserError(f"{res['config']['name']}: its demo scored other test pairs than {base['config']['name']}")
        epe = res["per_pair"]["methods"][res["demo"]["model"]]["epe3d_mm"]
        value = sum(epe) / sum(base_epe)
        out.append({"value": value, "ci95": paired_ratio_interval(epe, base_epe, subjects)})
    return out


def label(row: dict) -> str:
    """A candidate as the choice's sentences name it."""
    return f"{row['model']} ({row['epochs']} epochs)"


def choose(rows: list[dict], budget_s: float = DEMO_BUDGET_S) -> tuple[dict, str]:
    """The chosen candidate ({config, epochs}) and why: the first one that fits the budget
    and beats the first on the same pairs (interval below 1), else the first."""
    first = rows[0]
    reasons = []
    for r in rows[1:]:
        over = r["against_first"]
        paired = f"{over['value']:.2f}x {label(first)}'s EPE3D on the same pairs, interval "
        paired += f"[{over['ci95'][0]:.2f}, {over['ci95'][1]:.2f}]"
        fits, beats = r["seconds"] <= budget_s, over["ci95"][1] < 1
        if fits and beats:
            why = f"{label(r)} fits the demo's {budget_s:.0f} s ({r['seconds']:.0f} s) and is {paired}"
            return {k: r[k] for k in CHOICE_FIELDS}, why
        time_words = f"takes {r['seconds']:.0f} s" + ("" if fits else f", over the demo's {budget_s:.0f} s")
        reasons.append(f"{label(r)} {time_words} and is {paired}" + ("" if beats else ", not below 1"))
    return {k: first[k] for k in CHOICE_FIELDS}, "; ".join(reasons)


def run_choice(out: Path, plan: DemoPlan = PLAN, candidates=CANDIDATES, progress: bool = True) -> dict:
    """Every candidate's demo under ``out/<config>``, then OUT/demo_choice.json."""
    results = []
    for config, epochs in candidates:
        click.echo(f"[demo choice] the demo with --config {config} --epochs {epochs}")
        run = out / f"{config}_{epochs}"
        run_demo(run, replace(plan, config=config, epochs=epochs), progress=progress)
        results.append(json.loads((run / "results.json").read_text()))
    rows = [candidate_row(r) for r in results]
    for row, against in zip(rows, paired_against_first(results)):
        if against is not None:
            row["against_first"] = against
    chosen, why = choose(rows)
    choice = {
        "command": shlex.join(["python", "-m", "pipelines.demo.choice", *sys.argv[1:]]),
        "machine": machine_info(),
        "plan": json.loads(json.dumps({k: v for k, v in asdict(plan).items() if k not in CHOICE_FIELDS})),
        "budget_s": DEMO_BUDGET_S,
        "rows": rows,
        "chosen": chosen,
        "why": why,
    }
    write_json(out / DEMO_CHOICE.name, choice)
    return choice


@click.command(cls=GuardedCommand, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--out", type=click.Path(path_type=Path), default=Path("runs/demo_choice"), show_default=True)
@click.option("--publish", type=click.Path(path_type=Path), default=None, help="Copy demo_choice.json here.")
@click.option("--quiet", is_flag=True, help="No progress bars.")
def main(out: Path, publish: Path | None, quiet: bool):
    """Run the demo with each candidate model on the same data and choose the demo's model."""
    choice = run_choice(out, progress=not quiet)
    if publish is not None:
        publish.mkdir(parents=True, exist_ok=True)
        atomic_write(publish / DEMO_CHOICE.name, (out / DEMO_CHOICE.name).read_bytes())
    click.echo(f"chosen: {choice['chosen']} ({choice['why']})")


if __name__ == "__main__":
    main()
