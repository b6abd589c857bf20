"""Annotation of one frame pair (K, K+1): crop, part labels, per-part SE(3), flow.

Pure functions on numpy arrays; radar frame (X right, Y depth, Z up), metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from . import skeleton as sk
from .errors import UserError
from .mmbody import MeshFrame

SOLVERS = ("kinematic", "kabsch")
CROP_TARGETS = ("skeleton", "mesh")
#: How a return's flow is derived: the motion of the body surface its radar cell saw
#: (``mmflow_data.surface``; the default), its part's rigid transform (the paper's rule),
#: the motion of the nearest mesh vertices, or the mesh motion near joints blending into
#: the rigid one away from them (``blend_flow``).
FLOW_RULES = ("surface", "rigid", "mesh", "blend")
#: How a return's part is labelled: by the body surface its radar cell saw (the default)
#: or by the nearest bone segment (the paper's rule).
LABEL_RULES = ("surface", "bone")
#: The rules of the surface rule, which casts rays at the body model's triangles.
SURFACE_RULES = ("surface",)
#: The blend uses the mesh motion within BLEND_NEAR_M of the nearest body joint, where
#: skinning is least rigid, the rigid motion beyond BLEND_FAR_M, and a linear mix between.
BLEND_NEAR_M, BLEND_FAR_M = 0.05, 0.15
#: The body joints (pelvis to wrists, SMPL-X 0..21) whose distance drives the blend.
BODY_JOINTS = slice(0, 22)
#: Distances within this of the minimum count as a tie (m).
TIE_TOLERANCE_M = 1e-9


@dataclass(frozen=True)
class AnnotateConfig:
    """radius_m: crop radius; crop_to: 'skeleton' (bone segments, the paper's rule) or
    'mesh' (mesh vertices); solver: 'kinematic' or 'kabsch'; min_part_vertices: fewer
    vertices make a Kabsch part invalid; mesh_flow: also derive the non-rigid flow from
    the ``mesh_flow_k`` nearest vertices; flow: the rule of the stored ``flow``
    (FLOW_RULES); labels: the rule of the stored ``part`` (LABEL_RULES). The paper's
    protocol is ``PAPER_ANNOTATION``: flow 'rigid', labels 'bone'."""

    radius_m: float = 0.15
    crop_to: str = "skeleton"
    solver: str = "kinematic"
    min_part_vertices: int = 10
    mesh_flow: bool = False
    mesh_flow_k: int = 4
    flow: str = "surface"
    labels: str = "surface"

    @property
    def needs_faces(self) -> bool:
        """Whether a rule casts rays at the body model's triangles (``--body-model``)."""
        return self.flow in SURFACE_RULES or self.labels in SURFACE_RULES

    def __post_init__(self):
        if self.flow not in FLOW_RULES:
            raise UserError(f"unknown flow rule '{self.flow}' (choose from {', '.join(FLOW_RULES)})")
        if self.labels not in LABEL_RULES:
            raise UserError(f"unknown label rule '{self.labels}' (choose from {', '.join(LABEL_RULES)})")
        if self.solver not in SOLVERS:
            raise UserError(f"unknown solver '{self.solver}' (choose from {', '.join(SOLVERS)})")
        if self.crop_to not in CROP_TARGETS:
            raise UserError(f"unknown crop target '{self.crop_to}' (choose from {', '.join(CROP_TARGETS)})")
        if not np.isfinite(self.radius_m) or self.radius_m <= 0:
            raise UserError(f"--radius-m must be a positive finite number of metres, got {self.radius_m}")


#: The paper's protocol: nearest-bone labels and each part's rigid transform.
PAPER_ANNOTATION = AnnotateConfig(flow="rigid", labels="bone")


def point_segment_distance(
    points: np.ndarray, a: np.ndarray, b: np.ndarray, squared: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Exact distances (N, B) from points (N, 3) to segments a->b (B, 3) (squared when
    ``squared``), and the segment parameter t in [0, 1] of the nearest point.

    Expanded as |p-a|^2 - 2t (p-a).ab + t^2 |ab|^2 around the segments' centroid, so that
    the work is two (N, 3)x(3, B) products and in-place (N, B) passes, with no (N, B, 3)
    temporary.
    """
    origin = a.mean(axis=0)
    p = np.asarray(points, np.float64) - origin
    a, ab = a - origin, b - a
    ab2 = np.maximum(np.einsum("bc,bc->b", ab, ab), 1e-18)
    pa_ab = p @ ab.T
    pa_ab -= np.einsum("bc,bc->b", a, ab)  # (p - a) . ab
    d2 = p @ a.T
    d2 *= -2.0
    d2 += np.einsum("nc,nc->n", p, p)[:, None]
    d2 += np.einsum("bc,bc->b", a, a)  # |p - a|^2
    t = np.divide(pa_ab, ab2)
    np.maximum(t, 0.0, out=t)
    np.minimum(t, 1.0, out=t)
    # d2 -= t (2 pa_ab - t ab2)
    pa_ab *= 2.0
    pa_ab -= t * ab2
    pa_ab *= t
    d2 -= pa_ab
    np.maximum(d2, 0.0, out=d2)
    return (d2 if squared else np.sqrt(d2, out=d2)), t


def bone_distances2(points: np.ndarray, joints: np.ndarray, bones: np.ndarray = sk.BONES) -> np.ndarray:
    """Squared distances (N, B) m^2 from points (N, 3) to the skeleton's bone segments."""
    return point_segment_distance(points, joints[bones[:, 0]], joints[bones[:, 1]], squared=True)[0]


def nearest_bone(points: np.ndarray, joints: np.ndarray, bones: np.ndarray = sk.BONES) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest bone (N,) and its distance (N,).

    Tie-break: a point whose nearest bone point is a joint shared by several bones is
    at (numerically) the same distance from each of them; among bones within
    TIE_TOLERANCE_M of the minimum the one listed first in ``bones`` wins. BONES is
    ordered by child joint index, so the proximal bone wins (the upper arm over the
    forearm at the elbow, the spine over the collars at spine3).
    """
    if len(points) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    return _nearest_of(bone_distances2(points, joints, bones))


def _nearest_of(d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(bone index, distance) per row of squared distances (N, B), with nearest_bone's tie-break."""
    d2min = d2.min(axis=1).astype(np.float64)
    dmin = np.sqrt(d2min)
    # the first bone within the tolerance; the max() keeps the minimum itself in when the
    # tolerance is below the working precision
    threshold = np.maximum(d2min, (dmin + TIE_TOLERANCE_M) ** 2)
    idx = np.argmax(d2 <= threshold[:, None], axis=1)
    return idx, dmin


def label_margin_of(
    d2: np.ndarray, part: np.ndarray, bone_part: np.ndarray = sk.BONE_PART
) -> tuple[np.ndarray, np.ndarray]:
    """Margin (N,) m of part labels ``part`` (N,) from squared point-to-bone distances
    d2 (N, B): the distance to the nearest bone of another part minus the distance to
    the nearest bone of the label's own part, and that rival part (N,). Bones of one part
    are one, so a margin says how near a point is to another part's label."""
    if len(d2) == 0:
        return np.zeros(0), np.zeros(0, np.int64)
    own = bone_part[None, :] == np.asarray(part)[:, None]
    nearest_own = np.sqrt(np.where(own, d2, np.inf).min(axis=1))
    other = np.where(own, np.inf, d2)
    rival_bone = other.argmin(axis=1)
    margin = np.maximum(np.sqrt(other[np.arange(len(d2)), rival_bone]) - nearest_own, 0.0)  # 0 at a tie
    return margin, bone_part[rival_bone].astype(np.int64)


class Crop(NamedTuple):
    """The rows (K,) of a frame's points kept by a crop, their part (K,) uint8 and coarse
    class (K,) by nearest bone, and their label margin (K,) m with its rival part (K,)
    (``label_margin_of``)."""

    rows: np.ndarray
    part: np.ndarray
    coarse: np.ndarray
    margin_m: np.ndarray
    rival_part: np.ndarray


def _in_box(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Rows of points (N, 3) inside the box [lo, hi], compared column by column (the radar
    xyz is a strided view of the raw rows, where whole-row comparisons are slow)."""
    m = (points[:, 0] >= lo[0]) & (points[:, 0] <= hi[0])
    for c in (1, 2):
        m &= (points[:, c] >= lo[c]) & (points[:, c] <= hi[c])
    return np.flatnonzero(m)


#: Candidate points per distance block of the crop: (256, 54) float64 temporaries stay in
#: cache and under the allocator's mmap threshold, about 1.5x faster than one block.
CROP_BLOCK = 256


def skeleton_crop(
    points: np.ndarray, joints: np.ndarray, radius_m: float = 0.15, bones: np.ndarray = sk.BONES
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rows (K,) of the points within ``radius_m`` of any bone segment (exact distance),
    their nearest bone (K,) (tie-break as in ``nearest_bone``), and the label margin (K,)
    m with its rival part (K,) (``label_margin_of``), from one distance computation, after
    a bounding-box prefilter of the joints grown by the radius."""
    cand = _in_box(points, joints.min(axis=0) - radius_m, joints.max(axis=0) + radius_m)
    a, b = joints[bones[:, 0]], joints[bones[:, 1]]
    keep, bone, margin, rival = (
        [np.zeros(0, np.int64)],
        [np.zeros(0, np.int64)],
        [np.zeros(0)],
        [np.zeros(0, np.int64)],
    )
    for s in range(0, len(cand), CROP_BLOCK):
        rows = cand[s : s + CROP_BLOCK]
        d2, _ = point_segment_distance(points[rows], a, b, squared=True)
        inside = d2.min(axis=1) <= radius_m * radius_m
        keep.append(rows[inside])
        bone.append(_nearest_of(d2[inside])[0])
        m, r = label_margin_of(d2[inside], sk.BONE_PART[bone[-1]])
        margin.append(m)
        rival.append(r)
    return tuple(np.concatenate(x) for x in (keep, bone, margin, rival))


def crop_to_mesh(points: np.ndarray, vertices: np.ndarray, radius_m: float = 0.15) -> np.ndarray:
    """Mask (N,) of points within ``radius_m`` of any mesh vertex."""

    cand = _in_box(points, vertices.min(axis=0) - radius_m, vertices.max(axis=0) + radius_m)
    mask = np.zeros(len(points), bool)
    if cand.size:
        d, _ = cKDTree(vertices).query(points[cand], distance_upper_bound=radius_m)
        mask[cand] = np.isfinite(d)
    return mask


def label_parts(points: np.ndarray, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Part (N,) uint8 of the nearest bone (tie-break in ``nearest_bone``) and coarse class (N,)."""
    bone, _ = nearest_bone(points, joints)
    return parts_of_bones(bone)


def parts_of_bones(bone: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Part (N,) uint8 and coarse class (N,) of bone indices (N,)."""
    part = sk.BONE_PART[bone].astype(np.uint8)
    return part, sk.PART_COARSE[part]


def crop_and_label(points: np.ndarray, mesh: MeshFrame, cfg: AnnotateConfig) -> Crop:
    """The crop of ``cfg.crop_to`` of ``points``, labelled by nearest bone, with margins."""
    if cfg.crop_to == "mesh":
        keep = np.flatnonzero(crop_to_mesh(points, mesh.vertices, cfg.radius_m))
        d2 = bone_distances2(points[keep], mesh.joints)
        part, coarse = parts_of_bones(_nearest_of(d2)[0])
        return Crop(keep, part, coarse, *label_margin_of(d2, part))
    keep, bone, margin, rival = skeleton_crop(points, mesh.joints, cfg.radius_m)
    return Crop(keep, *parts_of_bones(bone), margin, rival)


def joint_part() -> np.ndarray:
    """Part of every joint (55,): the part it drives, else that of its nearest driving
    ancestor (``skeleton.JOINT_PART``)."""
    return sk.JOINT_PART.copy()


def vertex_parts(vertices: np.ndarray, joints: np.ndarray, skin_weights: np.ndarray | None = None) -> np.ndarray:
    """Part of every mesh vertex (V,): by the largest skinning weight when given
    (V, 55), else by the nearest bone at this frame."""
    if skin_weights is not None:
        return joint_part()[np.argmax(skin_weights, axis=1)]
    bone, _ = nearest_bone(vertices, joints)
    return sk.BONE_PART[bone]


@dataclass(frozen=True)
class PartTransforms:
    """Per-part rigid motion K -> K+1. transforms (P, 4, 4) (NaN where invalid),
    valid (P,), residual_mm (P,) RMS of |T v_K - v_K+1| over the part's vertices and
    max_residual_mm (P,) its largest (both NaN where invalid), n_vertices (P,)."""

    transforms: np.ndarray
    valid: np.ndarray
    residual_mm: np.ndarray
    n_vertices: np.ndarray
    max_residual_mm: np.ndarray


def mesh_global_rotations(mesh: MeshFrame) -> np.ndarray:
    """Global joint rotations (55, 3, 3) chained from the mmBody pose parameters."""
    return mesh.global_rotations


def kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Least-squares rigid fit b ~ R a + t of (M, 3) point sets; (None, None) when degenerate
    (fewer than three points or all points on a line)."""
    if len(a) < 3:
        return None, None
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    H = (a - ca).T @ (b - cb)
    U, S, Vt = np.linalg.svd(H)
    spread = np.linalg.svd(a - ca, compute_uv=False)
    if spread[1] < 1e-6 * max(spread[0], 1e-12):
        return None, None
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


@dataclass(frozen=True)
class PartLayout:
    """The mesh vertices grouped by part, fixed for a sequence (a vertex of the rigged mesh
    belongs to one part in every pose): ``order`` (V,) lists the vertices part by part
    (stable), part p owns ``order[bounds[p]:bounds[p + 1]]``, ``counts`` (P,)."""

    order: np.ndarray
    bounds: np.ndarray
    counts: np.ndarray

    @classmethod
    def of(cls, vertex_part: np.ndarray) -> "PartLayout":
        """The layout of vertex parts (V,) in [0, P)."""
        counts = np.bincount(vertex_part, minlength=sk.NUM_PARTS)
        order = np.argsort(vertex_part, kind="stable")
        return cls(order, np.concatenate([[0], np.cumsum(counts)]), counts)

    def grouped(self, vertices: np.ndarray) -> np.ndarray:
        """Vertices (V, 3) in part order. ``np.take`` along axis 0: about 4x faster than
        fancy indexing of (V, 3) rows (0.09 against 0.43 ms at V = 10475)."""
        return np.take(vertices, self.order, axis=0)

    def rows(self, p: int) -> slice:
        """Part p's rows of ``grouped``."""
        return slice(self.bounds[p], self.bounds[p + 1])


def solve_part_transforms(
    mesh_a: MeshFrame,
    mesh_b: MeshFrame,
    solver: str = "kinematic",
    vertex_part: np.ndarray | PartLayout | None = None,
    min_part_vertices: int = 10,
) -> PartTransforms:
    """Per-part SE(3) from frame a to frame b with ``solver``; ``vertex_part`` (V,) assigns
    vertices to parts (default: nearest bone at frame a), or is their ``PartLayout``
    (computed once for the many pairs of a sequence)."""
    if vertex_part is None:
        vertex_part = vertex_parts(mesh_a.vertices, mesh_a.joints)
    layout = vertex_part if isinstance(vertex_part, PartLayout) else PartLayout.of(vertex_part)
    P, counts = sk.NUM_PARTS, layout.counts
    va, vb = layout.grouped(mesh_a.vertices), layout.grouped(mesh_b.vertices)
    if solver == "kinematic":
        T = sk.part_rigid_motions(
            mesh_global_rotations(mesh_a), mesh_a.joints, mesh_global_rotations(mesh_b), mesh_b.joints
        )
        valid = np.isfinite(T).all(axis=(1, 2))
    elif solver == "kabsch":
        T = np.full((P, 4, 4), np.nan)
        valid = np.zeros(P, bool)
        for p in range(P):
            if counts[p] < min_part_vertices:
                continue
            R, t = kabsch(va[layout.rows(p)], vb[layout.rows(p)])
            if R is None:
                continue
            T[p] = np.eye(4)
            T[p, :3, :3], T[p, :3, 3] = R, t
            valid[p] = True
    else:
        raise ValueError(f"unknown solver '{solver}' (choose from {', '.join(SOLVERS)})")
    T[~valid] = np.nan
    residual, largest = part_residuals_mm(va, vb, T, layout)
    residual[~valid], largest[~valid] = np.nan, np.nan
    return PartTransforms(T, valid, residual, counts, largest)


def part_residuals_mm(
    va: np.ndarray, vb: np.ndarray, T: np.ndarray, layout: PartLayout
) -> tuple[np.ndarray, np.ndarray]:
    """RMS and largest |T_p v_a - v_b| (P,) mm over each part's vertices, from vertices
    (V, 3) in the layout's part order and transforms (P, 4, 4); NaN for a part without
    vertices or with a NaN transform. One small product per part, then whole-array passes
    and segment reductions: 1.8-2.0x faster than every step per part (1.0 against 1.9 ms a
    pair at V = 10475, 20 parts)."""
    d = np.empty_like(va)
    for p in np.flatnonzero(layout.counts):
        np.matmul(va[layout.rows(p)], T[p, :3, :3].T, out=d[layout.rows(p)])
    d += np.repeat(T[:, :3, 3], layout.counts, axis=0)
    d -= vb
    d2 = np.einsum("vc,vc->v", d, d)
    rms, largest = np.full(len(T), np.nan), np.full(len(T), np.nan)
    filled = layout.counts > 0
    if filled.any():
        starts = layout.bounds[:-1][filled]  # empty parts own no rows, so the segments abut
        rms[filled] = np.sqrt(np.add.reduceat(d2, starts) / layout.counts[filled]) * 1000.0
        largest[filled] = np.sqrt(np.maximum.reduceat(d2, starts)) * 1000.0
    return rms, largest


def apply_transforms(transforms: np.ndarray, points: np.ndarray) -> np.ndarray:
    """T_i y_i (N, 3): per-point rigid transforms (N, 4, 4) applied to points (N, 3)."""
    return np.einsum("nij,nj->ni", transforms[:, :3, :3], points) + transforms[:, :3, 3]


def flow_from_parts(
    points: np.ndarray, part: np.ndarray, transforms: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Flow s_i = T_j p_i - p_i (N, 3) and its validity (N,); invalid parts give zero flow
    and flow_valid False, never an identity stand-in."""
    moved = apply_transforms(transforms[part], points)
    ok = valid[part]
    return np.where(ok[:, None], moved - points, 0.0), ok


def mesh_flow(points: np.ndarray, verts_a: np.ndarray, verts_b: np.ndarray, k: int = 4) -> np.ndarray:
    """Non-rigid flow (N, 3): the displacement of the nearest surface, interpolated by
    inverse distance from the k nearest vertices at frame a."""

    if len(points) == 0:
        return np.zeros((0, 3))
    d, idx = cKDTree(verts_a).query(points, k=k)
    d, idx = d.reshape(len(points), -1), idx.reshape(len(points), -1)
    w = 1.0 / np.maximum(d, 1e-6)
    w /= w.sum(axis=1, keepdims=True)
    return np.einsum("nk,nkc->nc", w, verts_b[idx] - verts_a[idx])


def joint_distance(points: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """Distance (N,) of each point to its nearest body joint (SMPL-X joints 0..21), m."""
    if len(points) == 0:
        return np.zeros(0)
    J = joints[BODY_JOINTS]
    return np.sqrt(((points[:, None, :] - J[None]) ** 2).sum(-1).min(axis=1))


def blend_flow(
    rigid: np.ndarray, mesh: np.ndarray, dist_m: np.ndarray, near_m: float = BLEND_NEAR_M, far_m: float = BLEND_FAR_M
) -> np.ndarray:
    """w * rigid + (1 - w) * mesh with w = clip((d - near) / (far - near), 0, 1): the mesh
    motion at the joints, the rigid one away from them. (N, 3)."""
    w = np.clip((dist_m - near_m) / (far_m - near_m), 0.0, 1.0)[:, None]
    return w * rigid + (1.0 - w) * mesh


def error_terms(
    points: np.ndarray,
    label: np.ndarray,
    true_part: np.ndarray,
    surface: np.ndarray,
    true_motion: np.ndarray,
    transforms: np.ndarray,
) -> dict[str, np.ndarray]:
    """The annotation error of the rigid rule split into its causes, each (N, 3), with
    p the labelled part, q the true part of the surface point x the return came from,
    y the (quantised) return and d the true motion of x:

        T_p y - y - d = (T_p - T_q) y          label: the wrong part's motion
                      + (T_q x - x - d)        skin: a rigid part against non-rigid skin
                      + (R_q - I) (y - x)      offset: moving the return's offset rigidly

    The three add up to the total exactly; 'offset' is what no per-point rule on quantised
    returns can avoid."""
    Tp, Tq = transforms[label], transforms[true_part]
    moved_p, moved_q, surf_q = apply_transforms(Tp, points), apply_transforms(Tq, points), apply_transforms(Tq, surface)
    offset = np.einsum("nij,nj->ni", Tq[:, :3, :3], points - surface) - (points - surface)
    return {
        "label": moved_p - moved_q,
        "skin": surf_q - surface - true_motion,
        "offset": offset,
        "total": moved_p - points - true_motion,
    }
