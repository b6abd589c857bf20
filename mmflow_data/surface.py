"""The surface rule: a return's part label and flow from the body surface inside its
radar cell, not from the return's own (quantised) position.

A detection of the Arbe radar sits at its cell's grid values (range bin, u = x / r,
w = z / r), up to a range bin and half an angle cell away from the surface that reflected
it. The rule casts ``rays_per_side``² rays across the return's angle cell at the frame-K
mesh, keeps the first hit of each (the visible surface), and weights every hit by the
radar's response to it: a Gaussian in range bins about the return's range, and, for the
flow, a Gaussian in Doppler bins about the return's measured radial velocity against the
hit's own radial motion on the mesh. Then

- the label is the part holding most of the weight: of the range weight in the frame alone,
  of the range and Doppler weight where the next frame's mesh gives the hits' motion;
- the flow is the weighted mean of the hits' displacements on the mesh (each hit's
  barycentric mix of its triangle's vertex displacements K -> K+1), i.e. the motion of
  the surface the cell saw; on a rigidly moving part it is exactly T x - x at the
  weighted mean hit x;
- the bound is a floor plus a multiple of the hits' weighted spread about that mean.

A return whose cell sees no weighted hit (a ghost behind the body, a cell on the body's
edge) keeps the paper's rigid rule and its bound; ``found`` says which returns did.
Radar frame (X right, Y depth, Z up), radar at the origin, metres.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import arbe
from . import skeleton as sk

#: Rays per side of a return's angle cell: 5 x 5 rays left 0.5 % of returns without a
#: hit on a synthetic dev root (6 subjects, 18,889 returns; 3 x 3: 1.9 %) and brought
#: the flow's mean error within 0.01 mm of 7 x 7.
RAYS_PER_SIDE = 5
#: Width (sigma, bins) of the radar's response in range and in Doppler: the point-spread
#: the synthetic radar was calibrated to on the real frame (returns per angle cell). The
#: flow's mean error moved by < 0.04 mm between 0.4 and 1.0 bins on the dev root.
RANGE_SIGMA_BINS = 0.6
DOPPLER_SIGMA_BINS = 0.6
#: A hit farther than this from the return in range or Doppler (bins) gets no weight:
#: the point-spread reaches one bin, quantisation half a bin more.
RESPONSE_REACH_BINS = 2.0
#: The bound: BOUND_FLOOR_M plus BOUND_SPREAD_TIMES x the hits' weighted spread.
#: Calibrated on the dev root: it covered 99.0 % of the flow errors with a median of
#: 0.72 mm (spread alone, x 1.5: 95.2 %).
BOUND_FLOOR_M = 1e-4
BOUND_SPREAD_TIMES = 2.0


class CellHits(NamedTuple):
    """First hits of the rays across each return's cell: for N returns and S = rays per
    cell, hit (N, S) bool, range_m (N, S), triangle (N, S) face index (0 where no hit),
    bary (N, S, 3) barycentric weights of the triangle's vertices, dirs (N, S, 3)."""

    hit: np.ndarray
    range_m: np.ndarray
    triangle: np.ndarray
    bary: np.ndarray
    dirs: np.ndarray


class SurfaceFlow(NamedTuple):
    """The surface rule's flow (N, 3) m per frame, the weighted mean hit (N, 3) m, the
    hits' weighted spread about the flow (N,) m, the part holding most of the weight (N,),
    and found (N,): whether any hit of the cell had weight (elsewhere flow, spread and part
    are 0 and the caller keeps another rule)."""

    flow: np.ndarray
    surface_point: np.ndarray
    spread_m: np.ndarray
    part: np.ndarray
    found: np.ndarray


def cell_ray_directions(points: np.ndarray, rays_per_side: int = RAYS_PER_SIDE) -> np.ndarray:
    """Unit directions (N, S², 3) of a grid of rays across each return's angle cell
    (u ± U_STEP / 2, w ± W_STEP / 2 about the return's own u, w); with one ray per side,
    the ray through the return itself."""
    points = np.asarray(points, np.float64)
    r = np.maximum(np.linalg.norm(points, axis=1), 1e-9)
    offsets = (np.arange(rays_per_side) + 0.5) / rays_per_side - 0.5
    du, dw = (a.ravel() for a in np.meshgrid(offsets, offsets, indexing="ij"))
    u = (points[:, 0] / r)[:, None] + du[None] * arbe.U_STEP
    w = (points[:, 2] / r)[:, None] + dw[None] * arbe.W_STEP
    return np.stack([u, np.sqrt(np.clip(1.0 - u * u - w * w, 0.0, None)), w], axis=-1)


def cast_cell_rays(vertices: np.ndarray, faces: np.ndarray, dirs: np.ndarray) -> CellHits:
    """First hits on the mesh (vertices (V, 3), faces (F, 3)) of rays from the radar at the
    origin along ``dirs`` (N, S, 3)."""
    # deferred: open3d takes about 3 s to import, and only the surface rule casts rays
    import open3d as o3d

    n, s = dirs.shape[:2]
    if n == 0:
        empty = np.zeros((0, s))
        return CellHits(empty.astype(bool), empty, empty.astype(np.int64), np.zeros((0, s, 3)), dirs)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)),
    )
    flat = dirs.reshape(-1, 3)
    rays = np.concatenate([np.zeros_like(flat), flat], axis=1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy().astype(np.float64)
    hit = np.isfinite(t)
    uv = ans["primitive_uvs"].numpy().astype(np.float64)
    bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=-1)
    triangle = np.where(hit, ans["primitive_ids"].numpy().astype(np.int64), 0)
    return CellHits(
        hit.reshape(n, s), np.where(hit, t, 0.0).reshape(n, s), triangle.reshape(n, s), bary.reshape(n, s, 3), dirs
    )


def cell_hits(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, rays_per_side: int = RAYS_PER_SIDE
) -> CellHits:
    """The first hits on the mesh (vertices (V, 3), faces (F, 3)) of the rays across each
    return's angle cell, for returns ``points`` (N, 3): what the labels and the flow weigh."""
    return cast_cell_rays(vertices, faces, cell_ray_directions(np.asarray(points, np.float64), rays_per_side))


def range_weights(hits: CellHits, points: np.ndarray) -> np.ndarray:
    """The radar's range response (N, S) to each hit of a return's cell: a Gaussian of
    RANGE_SIGMA_BINS about the return's range, 0 beyond RESPONSE_REACH_BINS or without a hit."""
    z = (hits.range_m - np.linalg.norm(points, axis=1)[:, None]) / arbe.RANGE_STEP_M
    return _response(z, RANGE_SIGMA_BINS) * hits.hit


def _response(z_bins: np.ndarray, sigma_bins: float) -> np.ndarray:
    return np.where(np.abs(z_bins) <= RESPONSE_REACH_BINS, np.exp(-0.5 * (z_bins / sigma_bins) ** 2), 0.0)


def hit_points(hits: CellHits, faces: np.ndarray, vertex_values: np.ndarray) -> np.ndarray:
    """A per-vertex quantity (V, C) at every hit (N, S, C), mixed by the hit's barycentric
    weights over its triangle's vertices."""
    return np.einsum("nsk,nskc->nsc", hits.bary, vertex_values[faces[hits.triangle]])


def surface_labels(
    points: np.ndarray, hits: CellHits, faces: np.ndarray, vertex_part: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Part (N,) holding the most range weight among the ``hits`` (``cell_hits``) of each
    return's cell, and found (N,): whether any hit had weight (elsewhere the part is 0 and
    the caller keeps another label). The frame-level label; ``surface_flow`` refines it
    with the Doppler."""
    weight = range_weights(hits, np.asarray(points, np.float64))
    return heaviest_part(hits, weight, faces, vertex_part), weight.sum(axis=1) > 0


def heaviest_part(hits: CellHits, weight: np.ndarray, faces: np.ndarray, vertex_part: np.ndarray) -> np.ndarray:
    """The part (N,) holding the most ``weight`` (N, S) among each cell's hits; a hit's part
    is that of its triangle's vertex of largest barycentric weight."""
    corner = np.take_along_axis(faces[hits.triangle], hits.bary.argmax(axis=-1)[..., None], axis=-1)[..., 0]
    share = np.zeros((len(weight), sk.NUM_PARTS))
    np.add.at(share, (np.repeat(np.arange(len(weight)), weight.shape[1]), vertex_part[corner].ravel()), weight.ravel())
    return share.argmax(axis=1)


def surface_flow(
    points: np.ndarray,
    hits: CellHits,
    measured_radial_m: np.ndarray,
    vertices_a: np.ndarray,
    vertices_b: np.ndarray,
    faces: np.ndarray,
    vertex_part: np.ndarray,
    doppler_bin_m: float,
) -> SurfaceFlow:
    """The surface rule's flow and part of returns ``points`` (N, 3) from the mesh's motion
    ``vertices_a`` -> ``vertices_b`` (V, 3) with parts ``vertex_part`` (V,), weighting each
    of the ``hits`` of the return's cell (``cell_hits`` at ``vertices_a``) by the range
    response and by the Doppler response: its radial displacement on the mesh against the
    return's measured one ``measured_radial_m`` (N,) m per frame, in bins of
    ``doppler_bin_m`` (the radar's velocity bin as a displacement per frame)."""
    points = np.asarray(points, np.float64)
    moved = hit_points(hits, faces, vertices_b - vertices_a)
    radial = np.einsum("nsc,nsc->ns", moved, hits.dirs)
    weight = range_weights(hits, points) * _response(
        (radial - np.asarray(measured_radial_m)[:, None]) / doppler_bin_m, DOPPLER_SIGMA_BINS
    )
    total = weight.sum(axis=1)
    found = total > 0
    share = weight / np.where(found, total, 1.0)[:, None]
    flow = np.einsum("ns,nsc->nc", share, moved)
    surface = np.einsum("ns,nsc->nc", share, hit_points(hits, faces, vertices_a))  # on the mesh, in float64
    spread = np.sqrt(np.einsum("ns,ns->n", share, ((moved - flow[:, None]) ** 2).sum(axis=-1)))
    return SurfaceFlow(flow, surface, spread, heaviest_part(hits, weight, faces, vertex_part), found)


def surface_bound(spread_m: np.ndarray) -> np.ndarray:
    """The bound (N,) m on the surface rule's error at each return from its hits' spread (N,) m."""
    return BOUND_FLOOR_M + BOUND_SPREAD_TIMES * np.asarray(spread_m)
