"""``diff_model.predict.baselines``: the untrained rows, exactly."""

import numpy as np
import pytest

from diff_model.config import PART_MEAN_FLOW
from diff_model.predict.baselines import ORACLE_BASELINES, PartMeanFlow


def sample(flow, part, valid) -> dict:
    flow = np.asarray(flow, np.float64)
    return {"pc1": np.zeros_like(flow), "flow": flow, "part": np.asarray(part), "flow_valid": np.asarray(valid)}


def test_each_return_gets_its_parts_mean_valid_flow():
    flow = [[1.0, 0, 0], [3.0, 0, 0], [0, 2.0, 0], [9.0, 9.0, 9.0], [0, 0, 4.0]]
    got = PartMeanFlow().predict(sample(flow, [0, 0, 1, 1, 2], [True, True, True, False, False]))
    # part 0: the mean of both; part 1: its valid return only; part 2: no valid flow, zero
    assert got == pytest.approx(np.array([[2.0, 0, 0], [2.0, 0, 0], [0, 2.0, 0], [0, 2.0, 0], [0, 0, 0]]))


def test_a_part_that_only_translates_is_recovered_exactly():
    shift = np.array([0.004, -0.002, 0.001])
    flow = np.tile(shift, (6, 1))
    got = PartMeanFlow().predict(sample(flow, [3, 3, 3, 5, 5, 5], [True] * 6))
    assert np.abs(got - flow).max() == 0.0


def test_an_empty_frame_and_the_oracle_name():
    assert PartMeanFlow().predict(sample(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, bool))).shape == (0, 3)
    assert PartMeanFlow.name == PART_MEAN_FLOW and "oracle" in PART_MEAN_FLOW
    assert set(ORACLE_BASELINES.values()) == {PartMeanFlow}
