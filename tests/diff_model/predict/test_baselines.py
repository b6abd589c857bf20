"""``diff_model.predict.baselines``: the untrained rows, exactly."""

import numpy as np
import pytest

from diff_model.config import ANNOTATED_FLOW, PART_MEAN_FLOW, PART_MEAN_TRACK
from diff_model.predict.baselines import ORACLE_BASELINES, AnnotatedFlow, PartMeanFlow, PartMeanTrack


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
    assert set(ORACLE_BASELINES.values()) == {AnnotatedFlow, PartMeanFlow, PartMeanTrack}
    assert PartMeanTrack.name == PART_MEAN_TRACK and AnnotatedFlow.name == ANNOTATED_FLOW and "oracle" in ANNOTATED_FLOW


def test_the_annotated_flow_row_predicts_the_annotation_itself():
    flow = np.array([[0.001, 0.002, -0.003], [0.0, 0.0, 0.0]])
    assert np.array_equal(AnnotatedFlow().predict(sample(flow, [0, 1], [True, False])), flow)


def test_the_perfect_track_keeps_the_measured_radial_and_adds_the_mean_flows_tangential_share():
    # two returns of one part straight ahead and off to the side; the part moves 3 mm across and 4 mm away
    pc1 = np.array([[0.0, 3.0, 0.0], [3.0, 0.0, 0.0]])
    s = sample(np.tile([0.003, 0.004, 0.0], (2, 1)), [0, 0], [True, True])
    s["pc1"], s["prior_doppler"] = pc1, np.array([[0.0, 0.005, 0.0], [0.001, 0.0, 0.0]])
    got = PartMeanTrack().predict(s)
    # ahead (r = y): the measured 5 mm radial kept, the x share of the mean added; aside (r = x): the y share
    assert got == pytest.approx(np.array([[0.003, 0.005, 0.0], [0.001, 0.004, 0.0]]))


def test_the_rigid_part_track_under_an_infinite_ridge_is_the_part_track_and_names_itself():
    from diff_model.model.rigid import TwistPrior
    from diff_model.predict.baselines import PartTrack

    g = np.random.default_rng(0)
    window = {o: {"points": g.normal([0.3, 0.2, 3.0], 0.2, (30, 3)), "part": g.integers(0, 4, 30)} for o in (-2, -1, 1)}
    s = {"pc1": g.normal([0.3, 0.2, 3.0], 0.2, (30, 3)), "part": g.integers(0, 4, 30), "window": window}
    s["prior_doppler"] = 0.002 * s["pc1"] / np.linalg.norm(s["pc1"], axis=1, keepdims=True)
    plain, stiff = PartTrack((-2, -1, 1), 4), PartTrack((-2, -1, 1), 4, twist=TwistPrior(1e12, 1e12))
    assert np.allclose(stiff.predict(s), plain.predict(s), atol=1e-12)
    loose = PartTrack((-2, -1, 1), 4, twist=TwistPrior(rotation_ridge_m2=1e-6))
    assert not np.allclose(loose.predict(s), plain.predict(s), atol=1e-6)
    assert stiff.name.startswith("rigid part track") and stiff.name.endswith("[oracle: ground-truth part labels]")
