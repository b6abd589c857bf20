"""``pipelines.demo.choice``: the demo's model chosen by measurement, and the demo run with a
temporal model."""

import json

import pytest

from mmflow_data.predictions import Predictions
from pipelines.demo.choice import DEMO_BUDGET_S, choose, run_choice
from pipelines.demo.plan import DemoPlan, measured_choice
from pipelines.demo.render import choice_rows


def _row(config, seconds, value=None, hi=None):
    row = {"config": config, "epochs": 6, "model": config.upper(), "seconds": seconds, "epe3d_mm": 1.0}
    if value is not None:
        row["against_first"] = {"value": value, "ci95": [value - 0.1, hi]}
    return row


def test_a_candidate_replaces_the_first_only_inside_the_budget_and_below_it():
    first = _row("cpu", 200)
    assert choose([first, _row("t", DEMO_BUDGET_S + 1, 0.5, 0.6)]) == (
        {"config": "cpu", "epochs": 6},
        f"T (6 epochs) takes {DEMO_BUDGET_S + 1:.0f} s, over the demo's {DEMO_BUDGET_S:.0f} s and is 0.50x CPU "
        "(6 epochs)'s EPE3D on the same pairs, interval [0.40, 0.60]",
    )
    chosen, why = choose([first, _row("t", 250, 0.9, 1.02)])
    assert chosen["config"] == "cpu"
    expected = "T (6 epochs) takes 250 s and is 0.90x CPU (6 epochs)'s EPE3D on the same pairs, interval [0.80, 1.02]"
    assert why == expected + ", not below 1"
    chosen, why = choose([first, _row("t", 400, 0.7, 0.8), _row("u", 250, 0.8, 0.95), _row("v", 100, 0.5, 0.6)])
    assert chosen == {"config": "u", "epochs": 6}  # the first in order that fits and beats the first
    assert why.startswith("U (6 epochs) fits the demo's 300 s (250 s) and is 0.80x CPU (6 epochs)'s EPE3D")


@pytest.mark.slow
def test_the_choice_runs_both_demos_on_the_same_pairs(tmp_path, monkeypatch):
    plan = DemoPlan(
        train_sequences=2, test_scenes=("lab1",), test_sequences=1, frames=9, test_frames=9, epochs=1, config="tiny"
    )
    choice = run_choice(tmp_path / "c", plan, candidates=(("tiny", 1), ("tiny-t-causal", 1)), progress=False)
    rows = choice["rows"]
    assert [r["config"] for r in rows] == ["tiny", "tiny-t-causal"] and rows[0]["model"] == "DiFF"
    assert rows[1]["model"].startswith("DiFF-T, causal") and "against_first" in rows[1]
    assert rows[1]["against_first"]["value"] == pytest.approx(rows[1]["epe3d_mm"] / rows[0]["epe3d_mm"], rel=1e-4)
    assert (
        choice["chosen"]["config"] in ("tiny", "tiny-t-causal")
        and choice["chosen"]["epochs"] == 1
        and json.loads((tmp_path / "c" / "demo_choice.json").read_text())
    )
    # the temporal demo: its predictions file, its page and its report name DiFF-T
    temporal = tmp_path / "c" / "tiny-t-causal_1"
    res = json.loads((temporal / "results.json").read_text())
    assert res["demo"]["model"] == rows[1]["model"] and rows[1]["model"] in res["methods"]
    assert len(Predictions(temporal / "predictions.h5")) == res["methods"][rows[1]["model"]]["samples"]
    assert f"| {rows[1]['model']} |" in (temporal / "report.md").read_text()
    # the report quotes the choice only for the plan it was measured on
    monkeypatch.setattr("pipelines.demo.plan.DEMO_CHOICE", tmp_path / "c" / "demo_choice.json")
    assert measured_choice(plan) == choice and measured_choice(DemoPlan(**{**plan.__dict__, "seed": 1})) is None
    text = "\n".join(choice_rows(choice))
    chosen = choice["chosen"]
    assert f"the demo trains `--config {chosen['config']} --epochs 1` because {choice['why']}" in text
    assert f"| `tiny-t-causal` | 1 | {rows[1]['model']} |" in text
    # a plan that differs only in the chosen fields is the measured one
    assert measured_choice(DemoPlan(**{**plan.__dict__, "config": "cpu", "epochs": 6})) == choice
