"""The demo end to end: its report, its predictions file and page, and a rerun into its folder."""

import json

import numpy as np
import pytest

from mmflow_data.shards import ShardDataset
from pipelines.demo.plan import DemoPlan
from pipelines.demo.run import run_demo
from tests.conftest import assert_drawn_png, assert_rerenders


@pytest.mark.slow
def test_demo_tiny(tmp_path):
    report = run_demo(
        tmp_path / "demo",
        DemoPlan(
            train_sequences=2, test_scenes=("lab1",), test_sequences=1, frames=6, test_frames=6, epochs=1, config="tiny"
        ),
        progress=False,
    )
    text = report.read_text()
    assert "| DiFF |" in text and "| doppler |" in text and "| nearest |" in text
    for png in ("cumulative_epe.png", "part_transforms.png", "prediction.png"):
        assert_drawn_png(tmp_path / "demo" / png)
        assert f"]({png})" in text
    res = json.loads((tmp_path / "demo" / "results.json").read_text())
    assert set(res["methods"]) == {"DiFF", "zero", "doppler", "nearest"}
    # the whole test split predicted into one file, which scores to DiFF's row, and the page that shows it
    assert "](view.html)" in text and "](predictions.h5)" in text
    from mmflow_data.predictions import Predictions
    from mmflow_data.view import read_embedded

    page = read_embedded((tmp_path / "demo" / "view.html").read_text())
    assert page["prediction"] == "DiFF" and all("predicted" in f for f in page["frames"] if f["has_flow"])
    assert len(Predictions(tmp_path / "demo" / "predictions.h5")) == res["methods"]["DiFF"]["samples"]
    # the report's table shows the measured numbers, on every test pair of the shards
    index = json.loads((tmp_path / "demo" / "shards" / "index.json").read_text())
    for name, m in res["methods"].items():
        assert f"| {name} | {m['epe3d_mm']:.2f} | {m['acc3d_strict']:.2f} |" in text
        assert m["samples"] == index["splits"]["test"]
    # zero flow's EPE is the mean ground-truth flow magnitude, recomputed from the shards

    ds = ShardDataset(tmp_path / "demo" / "shards", "test")
    mags = [np.linalg.norm(ds[i]["flow"][ds[i]["flow_valid"]], axis=1).mean() * 1000 for i in range(len(ds))]
    assert res["methods"]["zero"]["epe3d_mm"] == pytest.approx(np.mean(mags), rel=1e-6)
    # intervals over the test subjects, the per-subject table, and the curve on validation subjects (not test)
    assert index["splits"]["val"] == 5 and res["intervals"]["subjects"] == 1
    assert [r["subject"] for r in res["per_subject"]] == ["test/lab1/sequence_0"]
    assert res["per_subject"][0]["ratio_to_prior"]["DiFF"] == pytest.approx(
        res["methods"]["DiFF"]["epe3d_mm"] / res["methods"]["doppler"]["epe3d_mm"]
    )
    assert [r["epoch"] for r in res["curve_intervals"]["DiFF"]] == [1] and "## How far from the plateau" in text
    assert_rerenders(tmp_path / "demo" / "results.json", report, text)
    # re-running into the same folder works (the demo owns it)
    run_demo(
        tmp_path / "demo",
        DemoPlan(
            train_sequences=2, test_scenes=("lab1",), test_sequences=1, frames=5, test_frames=5, epochs=1, config="tiny"
        ),
        progress=False,
    )
