"""``mmflow_data.surface``: the surface rule's rays, labels, flow and bound, exactly."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mmflow_data import arbe
from mmflow_data.surface import (
    BOUND_FLOOR_M,
    BOUND_SPREAD_TIMES,
    RESPONSE_REACH_BINS,
    cell_hits,
    cell_ray_directions,
    surface_bound,
    surface_flow,
    surface_labels,
)

#: A 2 m x 2 m square facing the radar at 3 m depth (two triangles), its left half part 3
#: and its right half part 7 (four vertices of each half; the halves meet at x = 0).
PLANE_Y_M = 3.0
VERTICES = np.array(
    [[-1, PLANE_Y_M, -1], [0, PLANE_Y_M, -1], [0, PLANE_Y_M, 1], [-1, PLANE_Y_M, 1],
     [0, PLANE_Y_M, -1], [1, PLANE_Y_M, -1], [1, PLANE_Y_M, 1], [0, PLANE_Y_M, 1]],
    np.float64,
)  # fmt: skip
FACES = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
VERTEX_PART = np.array([3, 3, 3, 3, 7, 7, 7, 7])
#: A rigid motion of the plane between the two frames: a small turn and a shift (m).
MOTION = Rotation.from_rotvec([0.02, -0.01, 0.03]).as_matrix(), np.array([0.004, -0.006, 0.002])
BIN_M = arbe.VELOCITY_STEP_MPS / arbe.FRAME_RATE_HZ  # one Doppler bin as a displacement per frame


def flow_of(points, measured, vertices_b, rays_per_side=5):
    """``surface_flow`` of returns on the plane moving to ``vertices_b``."""
    hits = cell_hits(points, VERTICES, FACES, rays_per_side)
    return surface_flow(points, hits, measured, VERTICES, vertices_b, FACES, VERTEX_PART, BIN_M)


def labels_of(points, rays_per_side=5):
    return surface_labels(points, cell_hits(points, VERTICES, FACES, rays_per_side), FACES, VERTEX_PART)


def moved(points):
    R, t = MOTION
    return points @ R.T + t


def radial(points, displacement):
    return np.einsum("nc,nc->n", displacement, points / np.linalg.norm(points, axis=1, keepdims=True))


def on_plane(x, z):
    return np.stack([np.asarray(x, float), np.full(len(x), PLANE_Y_M), np.asarray(z, float)], axis=1)


def test_a_return_on_a_rigidly_moving_surface_gets_exactly_that_surfaces_motion():
    points = on_plane([-0.3, 0.2, 0.45], [0.1, -0.2, 0.0])
    measured = radial(points, moved(points) - points)
    one = flow_of(points, measured, moved(VERTICES), 1)
    assert one.found.all()
    np.testing.assert_allclose(one.surface_point, points, atol=1e-6)  # the ray through the return hits it
    np.testing.assert_allclose(one.flow, moved(one.surface_point) - one.surface_point, atol=1e-12)
    # with rays across the cell, the motion of the weighted mean hit: affine in the hits
    many = flow_of(points, measured, moved(VERTICES))
    np.testing.assert_allclose(many.flow, moved(many.surface_point) - many.surface_point, atol=1e-9)
    assert np.abs(many.surface_point - points).max() < np.linalg.norm(points, axis=1).max() * arbe.W_STEP


def test_a_return_displaced_along_its_ray_is_projected_back_to_its_surface_point():
    surface = on_plane([-0.3, 0.2], [0.1, -0.2])
    ray = surface / np.linalg.norm(surface, axis=1, keepdims=True)
    points = surface + 0.05 * ray  # half a range bin behind the surface, as a quantised return lies
    measured = radial(surface, moved(surface) - surface)
    got = flow_of(points, measured, moved(VERTICES), 1)
    np.testing.assert_allclose(got.surface_point, surface, atol=1e-6)
    np.testing.assert_allclose(got.flow, moved(surface) - surface, atol=1e-8)
    assert got.spread_m == pytest.approx(np.zeros(2), abs=1e-12)  # one hit: no spread


def test_the_radars_response_leaves_out_hits_beyond_its_reach():
    surface = on_plane([0.2], [0.1])
    ray = surface / np.linalg.norm(surface)
    motion = moved(VERTICES)
    measured = radial(surface, moved(surface) - surface)
    far = surface + (RESPONSE_REACH_BINS + 0.1) * arbe.RANGE_STEP_M * ray  # too far behind the surface
    assert not flow_of(far, measured, motion, 1).found[0]
    off = measured + (RESPONSE_REACH_BINS + 0.1) * BIN_M  # a Doppler that no hit of the cell shows
    assert not flow_of(surface, off, motion, 1).found[0]
    beside = np.array([[3.0, 3.0, 0.0]])  # a cell where the rays miss the mesh
    got = flow_of(beside, measured, motion)
    assert not got.found[0] and np.array_equal(got.flow, np.zeros((1, 3)))


def test_labels_come_from_the_part_of_the_surface_the_cell_saw():
    # 4 cm either side of the seam at x = 0: nearer the seam than a cell is wide, still on one side
    points = on_plane([-0.04, 0.04, -0.5], [0.0, 0.0, 0.3])
    part, found = labels_of(points, 1)
    assert found.all() and part.tolist() == [3, 7, 3]
    # the cell straddling the seam goes to the side holding most of its rays
    straddle = on_plane([0.2 * arbe.U_STEP * PLANE_Y_M], [0.0])
    part, _ = labels_of(straddle)
    assert part.tolist() == [7]
    part, found = labels_of(np.array([[3.0, 3.0, 0.0]]))
    assert not found[0]


def test_rays_span_the_returns_angle_cell():
    points = np.array([[0.5, 3.0, 0.2]])
    dirs = cell_ray_directions(points, 3)
    r = np.linalg.norm(points)
    assert dirs.shape == (1, 9, 3) and np.allclose(np.linalg.norm(dirs, axis=-1), 1.0)
    u, w = dirs[0, :, 0], dirs[0, :, 2]
    assert u.mean() == pytest.approx(points[0, 0] / r) and w.mean() == pytest.approx(points[0, 2] / r)
    assert u.max() - u.min() == pytest.approx(2 / 3 * arbe.U_STEP) and w.max() - w.min() == pytest.approx(
        2 / 3 * arbe.W_STEP
    )
    assert np.allclose(cell_ray_directions(points, 1)[0, 0], points[0] / r)


def test_the_bound_is_the_floor_plus_a_multiple_of_the_spread():
    assert surface_bound(np.array([0.0, 0.001])) == pytest.approx(
        [BOUND_FLOOR_M, BOUND_FLOOR_M + BOUND_SPREAD_TIMES * 0.001]
    )


def test_no_returns():
    got = flow_of(np.zeros((0, 3)), np.zeros(0), moved(VERTICES))
    assert got.flow.shape == (0, 3) and got.found.shape == (0,)
    part, found = labels_of(np.zeros((0, 3)))
    assert part.shape == (0,) and found.shape == (0,)


def test_the_doppler_picks_the_surface_a_return_came_from_where_two_share_its_cell():
    # the left half (part 3) stands, the right half (part 7) recedes 5 mm: over two Doppler bins apart
    recede = np.where(VERTEX_PART[:, None] == 7, [0.0, 0.005, 0.0], 0.0)
    seam = on_plane([0.0], [0.1])  # its cell straddles both halves at the same range
    standing = flow_of(seam, np.zeros(1), VERTICES + recede)
    assert standing.part.tolist() == [3] and np.abs(standing.flow).max() < 1e-12
    away = radial(seam, np.array([[0.0, 0.005, 0.0]]))
    receding = flow_of(seam, away, VERTICES + recede)
    assert receding.part.tolist() == [7] and receding.flow[0] == pytest.approx([0.0, 0.005, 0.0])


def test_zero_area_triangles_are_never_hit():
    points = on_plane([-0.3, 0.2], [0.1, -0.2])
    degenerate = np.concatenate([FACES, [[0, 0, 1], [5, 5, 5]]])  # a segment and a point: no area
    plain = cell_hits(points, VERTICES, FACES)
    got = cell_hits(points, VERTICES, degenerate)
    assert np.array_equal(got.hit, plain.hit) and np.array_equal(got.triangle, plain.triangle)
