"""The model study at tiny size: it runs, reports and resumes, and its budget sets the
epochs."""

import json
from dataclasses import replace

import pytest

from diff_model.config import CONFIGS
from mmflow_data.errors import UserError
from pipelines.benchmark.plan import END_TIMES
from pipelines.study.factors import FACTORS
from pipelines.study.plan import StudyData, run_config
from pipelines.study.run import reevaluated_run, run_study
from tests.conftest import assert_rerenders

TINY = CONFIGS["tiny"]


@pytest.mark.slow
def test_the_study_runs_and_reports(tmp_path):

    data = StudyData(train_subjects=2, frames=4, val_subjects=1, val_frames=4, sample_budget=8, config="tiny")
    report = run_study(
        tmp_path / "st",
        ["default", "warping"],
        1,
        data,
        tmp_path / "pub",
        progress=False,
        command="python -m pipelines.study --config tiny",
    )
    runs = json.loads((tmp_path / "pub" / "study.json").read_text())["runs"]
    assert [(r["factor"], r["setting"]) for r in runs] == [("default", "cpu config"), ("warping", "backward (PC-Warp)")]
    for r in runs:
        assert r["epochs"] == 4 and len(r["curve"]) == 4 and r["doppler_epe3d_mm"] > 0 and r["output_scale"] >= 0
    text = report.read_text()
    assert f"| {runs[1]['val_epe3d_mm']:.2f} |" in text and (tmp_path / "pub" / "study_curves.png").exists()
    assert all(r["train_doppler_epe3d_mm"] > 0 for r in runs) and f"| {runs[0]['train_ratio_to_doppler']:.2f} |" in text
    assert "python -m pipelines.study --config tiny" in text
    # each run keeps its validation errors per pair: the ratio's interval and the paired judgement come from them
    assert all(len(r["val_epe_per_pair"]) == len(r["val_pairs"]) == len(r["doppler_epe_per_pair"]) > 0 for r in runs)
    lo, hi = runs[1]["ratio_ci95"]
    assert f"| {runs[1]['ratio_to_doppler']:.2f} [{lo:.2f}, {hi:.2f}] |" in text and "paired interval" in text
    assert "## The default per validation subject" in text and f"| {runs[0]['val_pairs'][0][0]} |" in text
    assert_rerenders(tmp_path / "pub" / "study.json", tmp_path / "pub" / report.name, text)
    # resuming with other data settings would mix runs that do not compare: refused, naming the field

    with pytest.raises(UserError, match="sample_budget = 8, not 9"):
        run_study(tmp_path / "st", ["default"], 1, replace(data, sample_budget=9), None, progress=False)


def test_study_budget_multiplier_sets_the_epochs():

    data = StudyData(sample_budget=8000)
    assert run_config({}, 0, 1792, data).epochs == 5  # ceil(8000 / 1792)
    longer = run_config({"budget_x": 3}, 1, 1792, data)
    assert longer.epochs == 14 and longer.seed == 1  # ceil(24000 / 1792); not a config field
    assert run_config({}, 0, 10_000, data).epochs == 4  # at least 4 epochs
    assert any(o.get("budget_x") == 3 for settings in FACTORS.values() for _, o, _ in settings)


@pytest.mark.slow
def test_an_evaluation_only_setting_scores_the_defaults_weights_again(tmp_path):
    """The ODE-steps rows train nothing: they score the default run's weights of their seed
    on the same validation pairs; at the default's own steps that is the default's row."""
    data = StudyData(train_subjects=2, frames=9, val_subjects=1, val_frames=9, sample_budget=8, config="tiny-t-causal")
    report = run_study(tmp_path / "st", ["default", "ODE steps"], 1, data, None, progress=False, only=("1 ODE step",))
    runs = json.loads((tmp_path / "st" / "study.json").read_text())["runs"]
    default, one_step = runs
    # each temporal run is scored with its sampler stopped at every end time, on its validation pairs: at the
    # config's own end (t = 1) that is its validation score
    ends = default["val_end_times"]
    assert [e["end_time"] for e in ends] == list(END_TIMES)
    assert ends[-1]["epe3d_mm"] == pytest.approx(default["val_epe3d_mm"], rel=1e-6)
    end_over_start = ends[-1]["ratio_to_doppler"] / ends[0]["ratio_to_doppler"]
    assert "## Where each run's sampler should stop" in report.read_text()
    assert f"| {end_over_start:.3f} |" in report.read_text()
    assert [r["setting"] for r in runs] == ["tiny-t-causal config", "1 ODE step (the default's weights)"]
    assert one_step["trained_by"] == "default__tiny-t-causal_config__seed0" and len(one_step["curve"]) == 1
    assert sorted(p.name for p in (tmp_path / "st" / "runs").iterdir()) == ["default__tiny-t-causal_config__seed0"]
    assert one_step["val_pairs"] == default["val_pairs"] and one_step["val_epe_per_pair"] != default["val_epe_per_pair"]
    again = reevaluated_run(
        tmp_path / "st", ("ODE steps", "x", {"steps": CONFIGS["tiny-t-causal"].steps}), "base", 0, data
    )
    assert again["val_epe_per_pair"] == default["val_epe_per_pair"] and again["val_epe3d_mm"] == default["val_epe3d_mm"]
    with pytest.raises(UserError, match="scores the default's weights of seed 1"):
        reevaluated_run(tmp_path / "st", ("ODE steps", "x", {"steps": 1}), "base", 1, data)
