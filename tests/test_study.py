"""The model study at tiny size: it runs, reports and resumes, and its budget sets the
epochs."""

import json
from dataclasses import replace

import pytest

from diff_model.config import CONFIGS
from mmflow_data.errors import UserError
from pipelines.report import render
from pipelines.study import StudyData, run_config, run_study
from pipelines.study_factors import FACTORS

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
    # the published study.json alone rebuilds the same report
    assert render(tmp_path / "pub" / "study.json").read_text() == text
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
