"""A procedural SMPL-X-compatible body model, written as an ``SMPLX_*.npz`` that the real
``smplx`` package loads and poses.

The surface is a set of closed tubes with capped ends (torso, neck, head, collars,
limbs, hands, feet) laid along the rest skeleton of a real mmBody subject. Model frame:
Y up, X the subject's left, Z the subject's front, metres; the rest pelvis sits below
the model origin, as in SMPL-X. Shape components 0..4 carry meaning (height, girth,
limb length, shoulder width, belly depth); the rest are zero, as are pose correctives.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from ..files import atomic_write
from ..mmbody import NUM_VERTICES
from ..skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS

NUM_SHAPE = 300
NUM_EXPRESSION = 100
NUM_POSE_BASIS = 486
#: Meaningful shape components (index into betas).
BETA_HEIGHT, BETA_GIRTH, BETA_LIMB_LENGTH, BETA_SHOULDERS, BETA_BELLY = range(5)


def load_rest_skeleton() -> tuple[np.ndarray, np.ndarray]:
    """Rest joints relative to the pelvis (55, 3) and the pelvis in the model frame (3,)."""
    data = json.loads(resources.files("mmflow_data.synth").joinpath("rest_skeleton.json").read_text())
    joints = np.array([data["rest_joints"][n] for n in JOINT_NAMES], dtype=np.float64)
    return joints, np.array(data["pelvis_rest_in_model_frame"], dtype=np.float64)


@dataclass(frozen=True)
class Tube:
    """A capped tube along control points. ``radii`` (K, 2) are the half-widths along
    ``lateral`` and along the third axis; ``drivers`` (K-1,) the joint driving each span;
    ``before``/``after`` the joints blended in at the two ends."""

    name: str
    points: np.ndarray
    radii: np.ndarray
    drivers: tuple[int, ...]
    before: int
    after: int
    lateral: tuple[float, float, float]
    rings: int
    around: int
    region: str  # torso | arm | leg | head


# a table of tubes, one per row, reads better than one argument per line
# fmt: off
def _tubes(J: np.ndarray, head_rings: int) -> list[Tube]:
    j = {n: i for i, n in enumerate(JOINT_NAMES)}
    X, Y = (1.0, 0, 0), (0, 1.0, 0)
    tubes = [
        Tube("torso", np.stack([J[0] - [0, 0.09, 0], J[0], J[3], J[6], J[9], J[12]]),
             np.array([[0.13, 0.09], [0.165, 0.105], [0.145, 0.095], [0.15, 0.1], [0.17, 0.105], [0.07, 0.06]]),
             (0, 0, 3, 6, 9), 0, 12, X, 44, 40, "torso"),
        Tube("neck", np.stack([J[12], J[15]]), np.array([[0.055, 0.05], [0.05, 0.05]]), (12,), 9, 15, X, 8, 24, "head"),
        Tube("head", np.stack([J[15] - [0, 0.03, 0], J[15] + [0, 0.08, 0.02], J[15] + [0, 0.19, 0.0]]),
             np.array([[0.065, 0.075], [0.08, 0.095], [0.05, 0.06]]), (15, 15), 12, 15, X, head_rings, 32, "head"),
    ]
    for side in ("left", "right"):
        s = 1.0 if side == "left" else -1.0
        col, sh, el, wr = j[f"{side}_collar"], j[f"{side}_shoulder"], j[f"{side}_elbow"], j[f"{side}_wrist"]
        mid1, mid3 = j[f"{side}_middle1"], j[f"{side}_middle3"]
        hip, kn, an, ft = j[f"{side}_hip"], j[f"{side}_knee"], j[f"{side}_ankle"], j[f"{side}_foot"]
        tip = J[mid3] + 0.6 * (J[mid3] - J[mid1]) / max(np.linalg.norm(J[mid3] - J[mid1]), 1e-6) * 0.05
        tubes += [
            Tube(f"{side}_collar", np.stack([J[col], J[sh]]), np.array([[0.06, 0.055], [0.055, 0.05]]),
                 (col,), 9, sh, Y, 10, 20, "torso"),
            Tube(f"{side}_arm", np.stack([J[sh] - [s * 0.02, 0, 0], J[el], J[wr]]),
                 np.array([[0.05, 0.05], [0.04, 0.04], [0.032, 0.028]]), (sh, el), col, wr, Y, 48, 20, "arm"),
            Tube(f"{side}_hand", np.stack([J[wr], J[mid1], J[mid3], tip]),
                 np.array([[0.018, 0.042], [0.016, 0.045], [0.012, 0.04], [0.008, 0.03]]),
                 (wr, mid1, mid1), el, mid1, Y, 14, 16, "arm"),
            Tube(f"{side}_leg", np.stack([J[hip] + [0, 0.05, 0], J[kn], J[an]]),
                 np.array([[0.085, 0.085], [0.055, 0.055], [0.04, 0.04]]), (hip, kn), 0, an, X, 56, 24, "leg"),
            Tube(f"{side}_foot",
                 np.stack([J[an] + [0, 0.02, -0.05], J[ft] + [0, 0.0, -0.02], J[ft] + [0, -0.01, 0.06]]),
                 np.array([[0.045, 0.04], [0.048, 0.03], [0.04, 0.02]]), (an, an), kn, an, X, 14, 16, "leg"),
        ]
    return tubes
# fmt: on


def _tube_mesh(t: Tube):
    """Vertices, faces (local ids), ring centres, driver weights (V, NUM_JOINTS) of one tube."""
    pts, radii = t.points, t.radii
    seg_len = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    s = np.linspace(0.0, cum[-1], t.rings)
    span = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg_len) - 1)
    frac = (s - cum[span]) / np.maximum(seg_len[span], 1e-9)
    centres = pts[span] + frac[:, None] * (pts[span + 1] - pts[span])
    r = radii[span] + frac[:, None] * (radii[span + 1] - radii[span])
    # round the two ends like a capsule
    end_taper = np.sqrt(np.clip(np.minimum(s, cum[-1] - s) / max(0.25 * min(seg_len[0], seg_len[-1]), 1e-6), 0, 1))
    r = r * (0.35 + 0.65 * end_taper)[:, None]
    axis = pts[span + 1] - pts[span]
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    lat = np.asarray(t.lateral, dtype=np.float64)
    e1 = lat - (axis @ lat)[:, None] * axis
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(axis, e1)
    ang = np.linspace(0.0, 2 * np.pi, t.around, endpoint=False)
    ring = (
        centres[:, None, :]
        + r[:, 0, None, None] * np.cos(ang)[None, :, None] * e1[:, None, :]
        + r[:, 1, None, None] * np.sin(ang)[None, :, None] * e2[:, None, :]
    )
    cap_a = centres[0] - axis[0] * 0.6 * r[0].mean()
    cap_b = centres[-1] + axis[-1] * 0.6 * r[-1].mean()
    verts = np.concatenate([ring.reshape(-1, 3), cap_a[None], cap_b[None]])
    centre_of = np.concatenate([np.repeat(centres, t.around, axis=0), centres[:1], centres[-1:]])
    # faces: quads between rings (outward winding), fans at the caps
    R, A = t.rings, t.around
    i = np.arange(R - 1)[:, None]
    k = np.arange(A)[None, :]
    a, b = i * A + k, i * A + (k + 1) % A
    c, d = (i + 1) * A + k, (i + 1) * A + (k + 1) % A
    quads = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    pa, pb = R * A, R * A + 1
    fan_a = np.stack([np.full(A, pa), np.arange(A), (np.arange(A) + 1) % A], -1)
    last = (R - 1) * A
    fan_b = np.stack([np.full(A, pb), last + (np.arange(A) + 1) % A, last + np.arange(A)], -1)
    faces = np.concatenate([quads, fan_a, fan_b])[:, [0, 2, 1]]  # outward normals
    # skinning: each ring belongs to its span's driver, blended with the neighbour near joints
    W = np.zeros((len(verts), NUM_JOINTS))
    blend = 0.25
    ring_w = np.zeros((R, NUM_JOINTS))
    for q in range(R):
        sp, f = span[q], frac[q]
        cur = t.drivers[sp]
        prev = t.drivers[sp - 1] if sp > 0 else t.before
        nxt = t.drivers[sp + 1] if sp + 1 < len(t.drivers) else t.after
        w_prev = 0.5 * max(0.0, 1.0 - f / blend)
        w_next = 0.5 * max(0.0, 1.0 - (1.0 - f) / blend)
        ring_w[q, prev] += w_prev
        ring_w[q, nxt] += w_next
        ring_w[q, cur] += 1.0 - w_prev - w_next
    W[: R * A] = np.repeat(ring_w, A, axis=0)
    W[R * A] = ring_w[0]
    W[R * A + 1] = ring_w[-1]
    return verts, faces, centre_of, W


@dataclass(frozen=True)
class ProceduralBody:
    """Arrays of the procedural model in SMPL-X layout (model frame, metres)."""

    v_template: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    shapedirs: np.ndarray
    J_regressor: np.ndarray
    rest_joints: np.ndarray
    region: np.ndarray  # per-vertex region name index (0 torso, 1 arm, 2 leg, 3 head)


def _affine_regressor(V: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices and weights (summing to 1) of the fewest nearest vertices (12 or more)
    whose affine combination reproduces ``target`` to 1e-9 m with well-conditioned
    weights (sum of |w| below 3), so that shape blends move the joint with its surface."""
    order = np.argsort(np.linalg.norm(V - target, axis=1), kind="stable")
    best = None
    for k in (12, 24, 48, 96, 192, 384, 768):
        idx = order[:k]
        A = np.vstack([V[idx].T, np.ones(k)])
        w = np.linalg.lstsq(A, np.append(target, 1.0), rcond=None)[0]
        if np.abs(A @ w - np.append(target, 1.0)).max() < 1e-9:
            if np.abs(w).sum() < 3.0:
                return idx, w
            if best is None or np.abs(w).sum() < np.abs(best[1]).sum():
                best = (idx, w)
    if best is not None:  # joints outside the surface (finger tips) need extrapolating weights
        return best
    raise RuntimeError(f"no affine vertex combination reproduces joint at {target}")


def build_procedural_body() -> ProceduralBody:
    """Build the procedural SMPL-X-compatible body (deterministic, no randomness)."""
    rest_rel, pelvis = load_rest_skeleton()
    J = rest_rel + pelvis
    others = sum(t.rings * t.around + 2 for t in _tubes(J, 3) if t.name != "head")
    head_around = 32
    head_rings = (NUM_VERTICES - others - 2) // head_around
    parts = [(_tube_mesh(t), t.region) for t in _tubes(J, head_rings)]
    verts, faces, centres, W, region = [], [], [], [], []
    region_ids = {"torso": 0, "arm": 1, "leg": 2, "head": 3}
    offset = 0
    for (v, f, c, w), reg in parts:
        verts.append(v)
        faces.append(f + offset)
        centres.append(c)
        W.append(w)
        region.append(np.full(len(v), region_ids[reg]))
        offset += len(v)
    V, F, C, W, region = map(np.concatenate, (verts, faces, centres, W, region))
    # pad to exactly 10475 vertices with copies of torso surface vertices (not in any face)
    n_pad = NUM_VERTICES - len(V)
    assert 0 <= n_pad < head_around + 2
    src = np.arange(n_pad) * 7 + 100
    V, C, W, region = (
        np.concatenate([V, V[src]]),
        np.concatenate([C, C[src]]),
        np.concatenate([W, W[src]]),
        np.concatenate([region, region[src]]),
    )
    W /= W.sum(axis=1, keepdims=True)

    shapedirs = np.zeros((NUM_VERTICES, 3, NUM_SHAPE + NUM_EXPRESSION))
    floor = np.array([0.0, V[:, 1].min(), 0.0])
    shapedirs[:, :, BETA_HEIGHT] = 0.035 * (V - floor)
    shapedirs[:, :, BETA_GIRTH] = 0.08 * (V - C) * np.array([1.0, 0.3, 1.0])
    j = {n: i for i, n in enumerate(JOINT_NAMES)}
    for side in ("left", "right"):
        for reg, root in ((1, f"{side}_shoulder"), (2, f"{side}_hip")):
            sel = (region == reg) & (np.sign(V[:, 0] - J[0, 0]) == (1 if side == "left" else -1))
            shapedirs[sel, :, BETA_LIMB_LENGTH] = 0.04 * (V[sel] - J[j[root]])
        arm = (region == 1) & (np.sign(V[:, 0]) == (1 if side == "left" else -1))
        shapedirs[arm, 0, BETA_SHOULDERS] = 0.015 * (1 if side == "left" else -1)
    torso = region == 0
    shapedirs[torso, 2, BETA_BELLY] = 0.3 * np.clip(V[torso, 2] - C[torso, 2], 0, None) * (V[torso, 1] < J[9, 1])

    Jreg = np.zeros((NUM_JOINTS, NUM_VERTICES))
    for q in range(NUM_JOINTS):
        idx, w = _affine_regressor(V, J[q])
        Jreg[q, idx] = w
    return ProceduralBody(V, F.astype(np.int64), W, shapedirs, Jreg, J, region)


def write_smplx_model(path: Path | str, body: ProceduralBody | None = None) -> Path:
    """Write the procedural body as an SMPL-X model file. The name must start with 'SMPLX_'."""
    path = Path(path)
    if not path.name.startswith("SMPLX_"):
        raise ValueError(f"{path}: smplx needs a model file name starting with 'SMPLX_'")
    body = body or build_procedural_body()
    kintree = np.stack([PARENTS.copy(), np.arange(NUM_JOINTS)]).astype(np.int64)
    kintree[0, 0] = 4294967295  # the official files store the root's parent as uint32 max
    n_faces = len(body.faces)
    arrays = dict(
        v_template=body.v_template,
        f=body.faces,
        shapedirs=body.shapedirs,
        posedirs=np.zeros((NUM_VERTICES, 3, NUM_POSE_BASIS)),
        J_regressor=body.J_regressor,
        weights=body.weights,
        kintree_table=kintree,
        hands_componentsl=np.eye(45),
        hands_componentsr=np.eye(45),
        hands_meanl=np.zeros(45),
        hands_meanr=np.zeros(45),
        lmk_faces_idx=(np.arange(51) * 37 % n_faces).astype(np.int64),
        lmk_bary_coords=np.full((51, 3), 1.0 / 3.0),
    )

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # a file object: np.savez would append '.npz' to a path
            np.savez(f, **arrays)

    return atomic_write(path, write)


def load_smplx(model_path: Path | str, batch_size: int = 1):
    """Load an SMPL-X model file through the real ``smplx`` package (16 betas, full hand pose)."""
    # deferred: loads smplx (4.5 s to import) and torch (4.3 s to import), which mmflow's other commands do not need
    import smplx

    return smplx.create(
        str(model_path),
        model_type="smplx",
        num_betas=16,
        use_pca=False,
        flat_hand_mean=True,
        batch_size=batch_size,
        num_expression_coeffs=10,
    )
