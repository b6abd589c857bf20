"""diff_model.evaluation.metrics (and the report names of predictors): the paper's metrics by hand."""

import numpy as np
import pytest

from diff_model.evaluation.metrics import aggregate, scene_flow_metrics
from diff_model.predict.predictors import method_label


def test_metrics_hand_computed():
    gt = np.array([[0.1, 0, 0], [0, 0.1, 0], [0, 0, 1.0], [0.0, 0.0, 0.0]])
    pred = gt + np.array([[0.02, 0, 0], [0, 0.04, 0], [0.04, 0, 0], [0, 0.06, 0]])
    m = scene_flow_metrics(pred, gt)
    assert m["epe3d_mm"] == pytest.approx(40.0)
    # strict: 0.02 m ok; 0.04 m no (rel 40 %); 0.04 m on |gt| = 1 m is rel 4 % -> no; 0.06 no
    assert m["acc3d_strict"] == pytest.approx(25.0)
    # relax: 0.02, 0.04 ok; 0.04 with rel 4 % ok; 0.06 no
    assert m["acc3d_relax"] == pytest.approx(75.0)
    agg = aggregate([m, scene_flow_metrics(gt, gt), scene_flow_metrics(gt + 0.005, gt)], [2.0, 4.0, 6.0])
    assert agg["epe3d_mm"] == pytest.approx((40.0 + 0.0 + 1000 * np.sqrt(3) * 0.005) / 3)
    assert agg["epe3d_distribution"] == {
        "0-1 mm": pytest.approx(100 / 3),
        "1-10 mm": pytest.approx(100 / 3),
        "10-100 mm": pytest.approx(100 / 3),
        "100-1000 mm": 0.0,
        ">1000 mm": 0.0,
    }
    assert agg["time_ms"] == 4.0


def test_oracle_label():
    assert "oracle" in method_label("DiFF", "radial_gt") and method_label("DiFF", "doppler") == "DiFF"
