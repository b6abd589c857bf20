import dataclasses

import numpy as np
import pytest
import torch

from mmflow_data import skeleton as sk
from mmflow_data.annotate import (
    AnnotateConfig,
    PartLayout,
    blend_flow,
    crop_and_label,
    crop_to_mesh,
    error_terms,
    flow_from_parts,
    label_parts,
    mesh_flow,
    nearest_bone,
    part_residuals_mm,
    point_segment_distance,
    solve_part_transforms,
    vertex_parts,
)
from mmflow_data.doppler import fit_doppler, measured_prior, radial_prior
from mmflow_data.mmbody import MeshFrame, MmBodyRoot
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.shards import ShardDataset
from mmflow_data.synth.body import load_smplx
from mmflow_data.synth.write import MODEL_FILE
from tests.conftest import apply_transform, crop_mask


def _rot(axis, angle):
    return sk.rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * angle)


def _moved(mesh: MeshFrame, R, t):
    """The same body after a whole-body rigid motion x -> R x + t."""
    pelvis_rest = mesh.joints[0] - mesh.transl  # transl is not the pelvis
    root = sk.rotation_to_axis_angle(R @ sk.rodrigues(mesh.root_orient))
    transl = R @ mesh.joints[0] + t - pelvis_rest
    return dataclasses.replace(
        mesh, transl=transl, root_orient=root, vertices=mesh.vertices @ R.T + t, joints=mesh.joints @ R.T + t
    )


@pytest.mark.slow
def test_point_segment_distance_matches_brute_force():
    rng = np.random.default_rng(1)
    P, A, B = rng.normal(size=(300, 3)), rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    d, t = point_segment_distance(P, A, B)
    s = np.linspace(0, 1, 20001)
    for b in range(20):
        seg = A[b] + s[:, None] * (B[b] - A[b])
        brute = np.min(np.linalg.norm(P[:, None] - seg[None], axis=-1), axis=1)
        assert np.all(d[:, b] <= brute + 1e-12) and np.all(brute - d[:, b] < 1e-3)


def test_crop_matches_brute_force(synth_root):
    seq = MmBodyRoot(synth_root).sequences[0]
    r, m = seq.radar(1), seq.mesh(1)
    mask = crop_mask(r.xyz, m.joints, 0.15)
    d, _ = point_segment_distance(r.xyz, m.joints[sk.BONES[:, 0]], m.joints[sk.BONES[:, 1]])
    assert np.array_equal(mask, d.min(axis=1) <= 0.15)
    assert 100 < mask.sum() < len(mask) / 3


def test_crop_and_label_equals_crop_then_label(synth_root):
    """The one-pass crop + labels equal the mask and a separate nearest-bone labelling,
    for both crop targets."""
    seq = MmBodyRoot(synth_root).sequences[0]
    r, m = seq.radar(2), seq.mesh(2)
    for target in ("skeleton", "mesh"):
        keep, part, coarse, *_ = crop_and_label(r.xyz, m, AnnotateConfig(crop_to=target))
        if target == "skeleton":
            assert np.array_equal(keep, np.flatnonzero(crop_mask(r.xyz, m.joints, 0.15)))
        p_ref, c_ref = label_parts(r.xyz[keep], m.joints)
        assert len(keep) > 50 and np.array_equal(part, p_ref) and np.array_equal(coarse, c_ref)


def test_part_residual_equals_per_vertex_formula(synth_root):
    """The residual's single-product form against |T_part v_a - v_b| vertex by vertex,
    with one part made invalid (NaN transform, NaN residual)."""
    seq = MmBodyRoot(synth_root).sequences[1]
    a, b = seq.mesh(2), seq.mesh(3)
    vp = vertex_parts(a.vertices, a.joints)
    pt = solve_part_transforms(a, b, "kabsch", vp, min_part_vertices=10)
    for p in range(sk.NUM_PARTS):
        sel = vp == p
        d = apply_transform(pt.transforms[p], a.vertices[sel]) - b.vertices[sel]
        assert np.isclose(pt.residual_mm[p], np.sqrt(np.mean(np.sum(d**2, axis=1))) * 1000, rtol=1e-9)
    vp2 = vp.copy()
    vp2[vp2 == sk.PART_NAMES.index("neck")] = sk.PART_NAMES.index("head")
    vp2[:5] = sk.PART_NAMES.index("neck")
    pt2 = solve_part_transforms(a, b, "kabsch", vp2, min_part_vertices=10)
    neck = sk.PART_NAMES.index("neck")
    assert np.isnan(pt2.residual_mm[neck]) and np.isfinite(np.delete(pt2.residual_mm, neck)).all()


def test_part_residuals_at_their_edges():
    """The segment-reduced residuals against |T_p v_a - v_b| part by part, with empty
    first, middle and last parts (their segments vanish), a one-vertex part and a part
    with a NaN transform."""
    rng = np.random.default_rng(3)
    P = sk.NUM_PARTS
    vertex_part = rng.choice([p for p in range(1, P - 1) if p != 7], size=400)
    vertex_part[vertex_part == 4] = 5
    vertex_part[17] = 4  # part 4 has one vertex
    layout = PartLayout.of(vertex_part)
    assert layout.counts[[0, 7, P - 1]].tolist() == [0, 0, 0] and layout.counts[4] == 1
    va, vb = rng.normal(size=(400, 3)), rng.normal(size=(400, 3))
    assert np.array_equal(layout.grouped(va), va[np.argsort(vertex_part, kind="stable")])
    T = np.tile(np.eye(4), (P, 1, 1))
    for p in range(P):
        T[p, :3, :3], T[p, :3, 3] = _rot(rng.normal(size=3), rng.uniform(0, 3)), rng.normal(size=3)
    T[9] = np.nan
    rms, largest = part_residuals_mm(layout.grouped(va), layout.grouped(vb), T, layout)
    for p in range(P):
        sel = vertex_part == p
        if not sel.any() or p == 9:
            assert np.isnan(rms[p]) and np.isnan(largest[p]), p
            continue
        d = np.linalg.norm(apply_transform(T[p], va[sel]) - vb[sel], axis=1) * 1000
        assert np.isclose(rms[p], np.sqrt(np.mean(d**2)), rtol=1e-12), p
        assert np.isclose(largest[p], d.max(), rtol=1e-12), p


def test_tie_break_prefers_the_proximal_bone():
    J = np.zeros((55, 3))
    J[sk.JOINT_NAMES.index("left_shoulder")] = [0, 0, 0]
    J[sk.JOINT_NAMES.index("left_elbow")] = [1, 0, 0]
    J[sk.JOINT_NAMES.index("left_wrist")] = [2, 0, 0]
    others = [j for j in range(55) if j not in (16, 18, 20)]
    J[others] = 50 + np.arange(len(others))[:, None] * np.array([3.0, 7.0, 11.0])  # far away
    p = np.array([[1.0, 0.0, 0.0], [1.0, 0.3, 0.0]])  # at the elbow, and beside it
    bone, dist = nearest_bone(p, J)
    upper_arm = int(np.flatnonzero((sk.BONES[:, 0] == 16) & (sk.BONES[:, 1] == 18))[0])
    forearm = int(np.flatnonzero((sk.BONES[:, 0] == 18) & (sk.BONES[:, 1] == 20))[0])
    assert upper_arm < forearm  # the proximal bone is listed first
    assert bone.tolist() == [upper_arm, upper_arm] and np.allclose(dist, [0.0, 0.3])
    part, coarse = label_parts(p, J)
    assert [sk.PART_NAMES[i] for i in part] == ["left_upper_arm", "left_upper_arm"]
    assert sk.COARSE_NAMES[coarse[0]] == "left_arm"


@pytest.mark.parametrize("solver", ["kinematic", "kabsch"])
def test_whole_body_rigid_motion(synth_root, solver):
    seq = MmBodyRoot(synth_root).sequences[0]
    a = seq.mesh(2)
    R, t = _rot([0.3, -0.2, 1.0], 0.4), np.array([0.2, -0.1, 0.05])
    b = _moved(a, R, t)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    pt = solve_part_transforms(a, b, solver)
    assert pt.valid.all()
    assert np.abs(pt.transforms - T).max() < 1e-6
    assert np.nanmax(pt.residual_mm) < 1e-3
    pts = seq.radar(2).xyz[crop_mask(seq.radar(2).xyz, a.joints)]
    part, _ = label_parts(pts, a.joints)
    flow, ok = flow_from_parts(pts, part, pt.transforms, pt.valid)
    assert ok.all() and np.abs(flow - (pts @ R.T + t - pts)).max() < 1e-6


def test_articulated_forearm_moves_only_forearm_and_hand(synth_root):
    model = load_smplx(synth_root / MODEL_FILE)
    seq = MmBodyRoot(synth_root).sequences[0]
    base = seq.mesh(0)

    def pose(elbow):
        body = base.body_pose.copy()
        body[sk.JOINT_NAMES.index("left_elbow") - 1] = elbow
        f = lambda x: torch.as_tensor(np.asarray(x).reshape(1, -1), dtype=torch.float64)  # noqa: E731
        out = model.to(torch.float64)(
            betas=f(base.betas),
            global_orient=f(base.root_orient),
            body_pose=f(body),
            transl=f(base.transl),
            left_hand_pose=torch.zeros(1, 45, dtype=torch.float64),
            right_hand_pose=torch.zeros(1, 45, dtype=torch.float64),
            jaw_pose=torch.zeros(1, 3, dtype=torch.float64),
            leye_pose=torch.zeros(1, 3, dtype=torch.float64),
            reye_pose=torch.zeros(1, 3, dtype=torch.float64),
            expression=torch.zeros(1, 10, dtype=torch.float64),
        )
        return dataclasses.replace(
            base, body_pose=body, vertices=out.vertices[0].detach().numpy(), joints=out.joints[0, :55].detach().numpy()
        )

    a, b = pose([0.0, -0.2, 0.0]), pose([0.0, -0.9, 0.3])
    pt = solve_part_transforms(a, b, "kinematic")
    moving = {sk.PART_NAMES[p] for p in range(sk.NUM_PARTS) if np.abs(pt.transforms[p] - np.eye(4)).max() > 1e-9}
    assert moving == {"left_forearm", "left_hand"}
    # the forearm turns about the elbow, which stays in place
    elbow = a.joints[sk.JOINT_NAMES.index("left_elbow")]
    p = sk.PART_NAMES.index("left_forearm")
    assert np.abs(apply_transform(pt.transforms[p], elbow[None]) - elbow).max() < 1e-9


def test_kinematic_and_kabsch_agree_on_procedural_body(synth_root):
    seq = MmBodyRoot(synth_root).sequences[1]
    for k, k1 in seq.pairs()[:4]:
        a, b = seq.mesh(k), seq.mesh(k1)
        vp = vertex_parts(a.vertices, a.joints)
        kin, kab = solve_part_transforms(a, b, "kinematic", vp), solve_part_transforms(a, b, "kabsch", vp)
        assert kin.valid.all() and kab.valid.all()
        for p in range(sk.NUM_PARTS):
            dR = kin.transforms[p][:3, :3] @ kab.transforms[p][:3, :3].T
            assert np.degrees(np.linalg.norm(sk.rotation_to_axis_angle(dR))) < 1.5
            # compare the motion of the part's own vertices, which is what the flow uses
            va = a.vertices[vp == p]
            d = apply_transform(kin.transforms[p], va) - apply_transform(kab.transforms[p], va)
            assert np.sqrt(np.mean(np.sum(d**2, axis=1))) * 1000 < 5.0


def test_kabsch_marks_small_parts_invalid(synth_root):
    seq = MmBodyRoot(synth_root).sequences[0]
    a, b = seq.mesh(0), seq.mesh(1)
    vp = vertex_parts(a.vertices, a.joints)
    vp[vp == sk.PART_NAMES.index("neck")] = sk.PART_NAMES.index("head")
    vp[:5] = sk.PART_NAMES.index("neck")  # only five vertices left
    pt = solve_part_transforms(a, b, "kabsch", vp, min_part_vertices=10)
    neck = sk.PART_NAMES.index("neck")
    assert not pt.valid[neck] and np.isnan(pt.transforms[neck]).all()
    flow, ok = flow_from_parts(np.ones((2, 3)), np.array([neck, 0]), pt.transforms, pt.valid)
    assert not ok[0] and ok[1] and np.all(flow[0] == 0)


def test_priors_and_doppler_fit_recover_sign_and_rate():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(2000, 3)) + [0, 4, 0]
    s = rng.normal(scale=0.02, size=(2000, 3))
    rad = radial_prior(s, p)
    rhat = p / np.linalg.norm(p, axis=1, keepdims=True)
    assert np.allclose(np.cross(rad, rhat), 0, atol=1e-12)
    assert np.allclose(np.einsum("nc,nc->n", s - rad, rhat), 0, atol=1e-12)
    g = np.einsum("nc,nc->n", s, rhat)
    for sign in (1, -1):
        v = sign * 25.0 * g + rng.normal(scale=0.02, size=len(g))
        fit = fit_doppler(v, g, fps=30.0, sign=1.0)
        assert fit.sign == sign and abs(fit.effective_fps - 25.0) < 0.5
        assert len(fit.warnings) == (2 if sign == -1 else 1)  # C always off, sign off when -1
        mp = measured_prior(p, v, fps=25.0, sign=sign)
        assert np.sqrt(np.mean(np.sum((mp - rad) ** 2, axis=1))) < 0.002


def test_annotate_config_rejects_unknown_solver():
    with pytest.raises(ValueError, match="unknown solver"):
        AnnotateConfig(solver="icp")


def test_mesh_crop_and_mesh_flow(synth_root):

    seq = MmBodyRoot(synth_root).sequences[0]
    r, m = seq.radar(1), seq.mesh(1)
    mask = crop_to_mesh(r.xyz, m.vertices, 0.15)
    near = r.xyz[np.linalg.norm(r.xyz - m.vertices.mean(0), axis=1) < 2.0]
    brute = np.array([np.min(np.linalg.norm(m.vertices - p, axis=1)) <= 0.15 for p in near])
    assert np.array_equal(crop_to_mesh(near, m.vertices, 0.15), brute) and brute.any()
    assert mask.sum() >= crop_mask(r.xyz, m.joints, 0.15).sum() * 0.8
    t = np.array([0.01, -0.02, 0.005])
    pts = r.xyz[mask]
    assert np.allclose(mesh_flow(pts, m.vertices, m.vertices + t), t, atol=1e-12)  # a translation is exact


def test_error_terms_add_up_to_the_total_and_vanish_where_they_should():

    rng = np.random.default_rng(0)
    T = np.tile(np.eye(4), (sk.NUM_PARTS, 1, 1))
    for p in range(sk.NUM_PARTS):
        T[p, :3, :3] = _rot(rng.normal(size=3), rng.uniform(0, 0.2))
        T[p, :3, 3] = rng.normal(scale=0.02, size=3)
    y = rng.normal(size=(200, 3)) + [0, 3, 0]
    x = y + rng.normal(scale=0.03, size=(200, 3))
    label, true = rng.integers(0, sk.NUM_PARTS, 200), rng.integers(0, sk.NUM_PARTS, 200)
    d = rng.normal(scale=0.01, size=(200, 3))
    t = error_terms(y, label, true, x, d, T)
    assert np.allclose(t["label"] + t["skin"] + t["offset"], t["total"], atol=1e-12)
    same = error_terms(y, true, true, x, d, T)
    assert np.abs(same["label"]).max() == 0.0
    rigid_truth = np.einsum("nij,nj->ni", T[true, :3, :3], x) + T[true, :3, 3] - x
    exact = error_terms(y, true, true, x, rigid_truth, T)
    assert np.abs(exact["skin"]).max() < 1e-12  # a rigid body: no skin term
    on_surface = error_terms(x, true, true, x, rigid_truth, T)
    assert np.abs(on_surface["total"]).max() < 1e-12  # returns on the surface, rigid motion: exact


@pytest.mark.slow
def test_flow_rules_in_prepare(synth_root, tmp_path):

    out = {}
    for rule in ("rigid", "mesh", "blend"):
        cfg = PrepareConfig(annotate=dataclasses.replace(PrepareConfig().annotate, flow=rule, mesh_flow=True))
        prepare(synth_root, tmp_path / rule, cfg, progress=False)
        out[rule] = ShardDataset(tmp_path / rule)
        assert out[rule].attrs().flow_rule == rule
    r, m, b = (out[k][0] for k in ("rigid", "mesh", "blend"))
    assert np.allclose(m["flow"], r["flow_mesh"]) and m["flow_valid"].all()
    assert not np.allclose(r["flow"], m["flow"])
    w_one = blend_flow(r["flow"], m["flow"], np.full(len(r["flow"]), 1.0))
    assert np.allclose(w_one, r["flow"]) and np.allclose(
        blend_flow(r["flow"], m["flow"], np.zeros(len(r["flow"]))), m["flow"]
    )
    with pytest.raises(ValueError, match="unknown flow rule"):
        AnnotateConfig(flow="magic")
