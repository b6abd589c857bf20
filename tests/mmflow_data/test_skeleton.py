import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mmflow_data import skeleton as sk
from tests.conftest import apply_transform, forward_kinematics


def test_parents_form_a_tree_rooted_at_pelvis():
    assert sk.PARENTS[0] == -1 and sk.JOINT_NAMES[0] == "pelvis"
    for j in range(1, sk.NUM_JOINTS):
        assert 0 <= sk.PARENTS[j] < j  # parents precede children: no cycles
        seen, p = set(), j
        while p != 0:
            assert p not in seen
            seen.add(p)
            p = sk.PARENTS[p]


def test_every_bone_belongs_to_exactly_one_part():
    assert sk.NUM_PARTS == 20 and len(sk.BONE_PART) == sk.NUM_BONES == 54
    assert set(sk.BONE_PART.tolist()) == set(range(sk.NUM_PARTS))
    names = lambda b: (sk.JOINT_NAMES[sk.BONES[b, 0]], sk.PART_NAMES[sk.BONE_PART[b]])  # noqa: E731
    for b in range(sk.NUM_BONES):
        parent, part = names(b)
        if (
            parent.startswith(("left_index", "left_thumb", "left_middle", "left_ring", "left_pinky"))
            or parent == "left_wrist"
        ):
            assert part == "left_hand"
        if sk.BONES[b, 1] in (22, 23, 24):
            assert part == "head"
    assert sorted(set(sk.PART_COARSE.tolist())) == list(range(6))


def test_rodrigues_round_trip():
    rng = np.random.default_rng(0)
    aa = rng.normal(size=(100, 3))
    aa *= (rng.uniform(0, 3.0, 100) / np.linalg.norm(aa, axis=1))[:, None]
    R = sk.rodrigues(aa)
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-12)
    assert np.allclose(sk.rotation_to_axis_angle(R), aa, atol=1e-9)


@pytest.mark.parametrize("gap", [1e-3, 1e-5, 1e-7])
def test_axis_angle_round_trip_near_pi_keeps_the_axis_sign(gap):
    """Near theta = pi the antisymmetric part of R vanishes; the axis (and its sign, for
    theta < pi) must still come back, not only up to a flip."""
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    aa = axes * (np.pi - gap)
    back = sk.rotation_to_axis_angle(sk.rodrigues(aa))
    assert np.abs(back - aa).max() < 1e-8
    assert np.allclose(sk.rodrigues(np.zeros((2, 3))), np.eye(3)) and sk.rodrigues(np.zeros((0, 3))).shape == (0, 3, 3)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_part_transforms_map_bones_to_their_new_position(seed):
    rng = np.random.default_rng(seed)
    rest = rng.normal(scale=0.3, size=(55, 3))
    poses = [sk.full_pose(rng.normal(size=3), rng.normal(scale=0.6, size=(21, 3))) for _ in range(2)]
    pelvis = [rng.normal(size=3) for _ in range(2)]
    (Ja, Ra), (Jb, Rb) = [forward_kinematics(p, rest, q) for p, q in zip(poses, pelvis)]
    T = sk.part_rigid_motions(Ra, Ja, Rb, Jb)
    for b, (p, c) in enumerate(sk.BONES):
        part = sk.BONE_PART[b]  # with flat hands, finger bones move rigidly with the wrist
        moved = apply_transform(T[part], np.stack([Ja[p], Ja[c]]))
        assert np.abs(moved - np.stack([Jb[p], Jb[c]])).max() < 1e-9
