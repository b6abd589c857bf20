"""Ground-truth confidence: the error bound against hand-built rotations and offsets, the
label margin against brute-force distances, the shards' new fields and their readers."""

import json
import shutil
from dataclasses import replace

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from diff_model.evaluation.evaluate import evaluate
from diff_model.evaluation.metrics import TRUSTED_BOUND_M
from diff_model.predict.baselines import UNTRAINED
from mmflow_data import skeleton as sk
from mmflow_data.annotate import label_margin_of, point_segment_distance
from mmflow_data.cli import main
from mmflow_data.confidence import LABEL_RISK_MARGIN_M, gt_error_bound, label_margin, offset_radius_m, rotation_angle
from mmflow_data.errors import UserError
from mmflow_data.export import ExportConfig, export
from mmflow_data.mmbody import MmBodyRoot
from mmflow_data.prepare import PrepareConfig, annotate_raw_pair
from mmflow_data.shards import ALL_FIELDS, ShardDataset
from mmflow_data.stats import shard_stats
from tests.conftest import assert_drawn_png


def _transforms(rotvecs, translations):
    T = np.tile(np.eye(4), (len(rotvecs), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rotvecs).as_matrix()
    T[:, :3, 3] = translations
    return T


def test_bound_holds_the_offset_term_for_any_offset_within_the_cell():
    rng = np.random.default_rng(0)
    n, parts = 4000, 3
    angles = np.array([0.0, 0.02, 0.2])  # rad per frame: still, a hand's swing, far beyond the body's
    axes = rng.normal(size=(parts, 3))
    T = _transforms(axes / np.linalg.norm(axes, axis=1, keepdims=True) * angles[:, None], rng.normal(size=(parts, 3)))
    y = rng.normal(size=(n, 3)) + np.array([0.0, 3.5, 0.0])  # returns about 3.5 m out
    part = rng.integers(0, parts, n)
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    e = direction * offset_radius_m(y)[:, None] * rng.uniform(0, 1, n)[:, None]
    e[:100] = direction[:100] * offset_radius_m(y[:100])[:, None]  # exactly at the radius
    far = np.ones(n)  # every margin wide: no label term
    bound = gt_error_bound(y, part, T, np.ones(parts, bool), np.zeros(parts), far, np.zeros(n, np.int64))
    R = T[part, :3, :3]
    offset_term = np.linalg.norm(np.einsum("nij,nj->ni", R, e) - e, axis=1)
    assert np.all(offset_term <= bound + 1e-12)
    assert np.allclose(bound[part == 0], 0.0)  # no rotation: an offset moves rigidly with its part
    assert np.allclose(rotation_angle(T[:, :3, :3]), angles)


def test_bound_adds_skin_and_the_rival_parts_motion_only_near_another_part():
    T = _transforms(np.zeros((2, 3)), np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]]))  # part 1 moves 1 cm more
    y = np.array([[0.0, 3.0, 0.0], [0.0, 3.0, 0.0], [0.0, 3.0, 0.0]])
    margin = np.array([LABEL_RISK_MARGIN_M / 2, LABEL_RISK_MARGIN_M * 2, LABEL_RISK_MARGIN_M / 2])
    valid = np.array([True, True])
    b = gt_error_bound(y, np.zeros(3, np.int64), T, valid, np.array([0.002, 0.0]), margin, np.array([1, 1, 0]))
    assert np.allclose(b, [0.002 + 0.01, 0.002, 0.002])  # no rotation: skin, plus the rival's 1 cm where near
    b = gt_error_bound(
        y, np.zeros(3, np.int64), T, np.array([False, True]), np.array([0.002, 0.0]), margin, np.array([1, 1, 0])
    )
    assert np.all(b == 0.0)  # an invalid part has no flow to bound


def _brute_distance(p, a, b, steps=20001):
    t = np.linspace(0.0, 1.0, steps)[:, None]
    return np.linalg.norm(a + t * (b - a) - p, axis=1).min()


def test_label_margin_equals_brute_force_distances_on_a_tiny_skeleton():
    joints = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.3], [0.2, 0.0, 0.35], [-0.2, 0.0, 0.35]])
    bones = np.array([[0, 1], [1, 2], [1, 3]])
    bone_part = np.array([0, 1, 1])  # two bones of one part: its margin is against part 0 only
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.3, 0.5, size=(40, 3))
    d = np.array([[_brute_distance(p, joints[i], joints[j]) for i, j in bones] for p in pts])
    part = bone_part[d.argmin(axis=1)]

    d2, _ = point_segment_distance(pts, joints[bones[:, 0]], joints[bones[:, 1]], squared=True)
    margin, rival = label_margin_of(d2, part, bone_part)
    own = np.where(bone_part[None] == part[:, None], d, np.inf).min(axis=1)
    other = np.where(bone_part[None] != part[:, None], d, np.inf).min(axis=1)
    assert np.allclose(margin, other - own, atol=1e-4) and np.all(rival == 1 - part)


def test_prepare_writes_both_fields_with_units_and_the_crop_margin_is_the_skeletons(shard_dir, synth_root):

    ds = ShardDataset(shard_dir, "train")
    s = ds[2]
    assert s["label_margin_m"].shape == s["gt_error_bound_m"].shape == (len(s["pc1"]),)
    assert np.all(s["label_margin_m"] >= 0) and np.all(s["gt_error_bound_m"][s["flow_valid"]] > 0)
    with h5py.File(shard_dir / ds.samples[2]["file"]) as f:
        assert f["label_margin_m"].attrs["units"] == "m" and f["gt_error_bound_m"].attrs["units"] == "m per frame"
        assert f.attrs["schema_version"] == 4
    seq = MmBodyRoot(synth_root).sequences[0]
    rec, mesh, *_ = annotate_raw_pair(seq, 2, PrepareConfig())
    margin, rival = label_margin(rec["points"], mesh.joints, rec["part"])
    assert np.allclose(margin, rec["label_margin_m"]) and np.all(rival == rec["rival_part"])
    assert set(sk.PART_NAMES[p] for p in rival) <= set(sk.PART_NAMES)


def test_mesh_and_blend_rules_write_no_bound(synth_root, tmp_path):

    cfg = PrepareConfig()
    seq = MmBodyRoot(synth_root).sequences[0]
    for rule in ("mesh", "blend"):
        rec, *_ = annotate_raw_pair(seq, 2, replace(cfg, annotate=replace(cfg.annotate, flow=rule)))
        assert "gt_error_bound_m" not in rec and "label_margin_m" in rec


def test_version_3_shards_still_read_without_the_new_fields(shard_dir, tmp_path):
    old = tmp_path / "v3"
    shutil.copytree(shard_dir, old)
    for path in old.rglob("*.h5"):
        with h5py.File(path, "r+") as f:
            f.attrs["schema_version"] = 3
            for name in ("label_margin_m", "gt_error_bound_m"):
                del f[name], f["frames/present"][name]
    idx = json.loads((old / "index.json").read_text())
    idx["schema_version"] = 3
    (old / "index.json").write_text(json.dumps(idx))
    s, new = ShardDataset(old, "train")[1], ShardDataset(shard_dir, "train")[1]
    assert "label_margin_m" not in s and "gt_error_bound_m" not in s
    assert np.array_equal(s["flow"], new["flow"]) and np.array_equal(s["pc1"], new["pc1"])


def test_stats_report_the_fields_and_the_bounds_coverage(shard_dir):

    st = shard_stats(shard_dir)
    ds = ShardDataset(shard_dir)
    errs, bounds = [], []
    for i in range(len(ds)):
        s = ds[i]
        ok = s["flow_valid"]
        errs.append(np.linalg.norm(s["flow"] - s["flow_true"], axis=1)[ok] * 1000)
        bounds.append(s["gt_error_bound_m"][ok] * 1000)
    e, b = np.concatenate(errs), np.concatenate(bounds)
    cov = st["gt_error_bound_coverage"]["all"]
    assert cov["coverage_pct"] == pytest.approx(np.mean(e <= b) * 100) and cov["returns"] == len(e)
    assert st["gt_confidence"]["all"]["gt_error_bound_mm"]["median"] == pytest.approx(np.median(b), rel=1e-6)
    assert set(st["gt_confidence"]["per_part"]) <= set(sk.PART_NAMES)


def test_schema_lists_both_fields():
    assert ALL_FIELDS["label_margin_m"].units == "m" and "gt_error_bound_m" in ALL_FIELDS


def test_eval_scores_the_confidence_subsets_pooled_over_returns(shard_dir):

    res = evaluate({"zero": UNTRAINED["zero"]()}, shard_dir, "test", progress=False, gt_confidence=True)
    sub = res["zero"]["aggregate"]["gt_confidence"]
    ds = ShardDataset(shard_dir, "test")
    trusted, every = [], []
    for i in range(len(ds)):
        s = ds[i]
        ok = s["flow_valid"]
        mag = np.linalg.norm(s["flow"][ok], axis=1) * 1000  # zero flow: the error is the flow itself
        trusted.append(mag[s["gt_error_bound_m"][ok] <= TRUSTED_BOUND_M])
        every.append(mag)
    t = np.concatenate(trusted)
    row = sub["bound <= 2 mm (trusted)"]
    assert row["returns"] == len(t) and row["epe3d_mm"] == pytest.approx(t.mean())
    assert row["share_pct"] == pytest.approx(len(t) / len(np.concatenate(every)) * 100)
    margin = sub["label margin < 2 cm (mislabel-prone)"]["returns"] + sub["label margin >= 2 cm"]["returns"]
    assert margin == len(np.concatenate(every))


def test_eval_refuses_gt_confidence_on_shards_without_the_fields(shard_dir, tmp_path):

    old = tmp_path / "nobound"
    shutil.copytree(shard_dir, old)
    for path in old.rglob("*.h5"):
        with h5py.File(path, "r+") as f:
            del f["gt_error_bound_m"], f["frames/present"]["gt_error_bound_m"]
    with pytest.raises(UserError, match="--gt-confidence needs gt_error_bound_m"):
        evaluate({"zero": UNTRAINED["zero"]()}, old, "test", progress=False, gt_confidence=True)


def test_both_exports_carry_the_confidence_fields(shard_dir, tmp_path):

    export(shard_dir, tmp_path / "dj", ExportConfig(), progress=False)
    sample = json.loads(next((tmp_path / "dj").glob("*/*/frame_1.json")).read_text())
    assert len(sample["gt_error_bound_m"]) == len(sample["label_margin_m"]) == len(sample["gt_flow"])
    export(shard_dir, tmp_path / "osf", ExportConfig(fmt="opensceneflow"), progress=False)
    with h5py.File(next((tmp_path / "osf").rglob("*.h5"))) as f:
        group = f[sorted(f)[0]]
        assert group["gt_error_bound_m"].shape == group["label_margin_m"].shape == (len(group["lidar"]),)


def test_inspect_colours_returns_by_the_bound(synth_root, tmp_path):

    seq = synth_root / "train" / "sequence_0"
    r = CliRunner().invoke(
        main,
        ["inspect", str(seq), "--frame", "2", "--plot", str(tmp_path / "b.png"), "--colour-by", "gt_error_bound_m"],
    )
    assert r.exit_code == 0, r.output
    assert_drawn_png(tmp_path / "b.png")
    r = CliRunner().invoke(
        main,
        [
            "inspect",
            str(seq),
            "--frame",
            "2",
            "--plot",
            str(tmp_path / "m.png"),
            "--colour-by",
            "gt_error_bound_m",
            "--flow",
            "mesh",
        ],
    )
    assert r.exit_code != 0 and "rigid flow rule only" in r.output and "Traceback" not in r.output


def test_stats_command_prints_the_bound_and_its_coverage(shard_dir):

    r = CliRunner().invoke(main, ["stats", str(shard_dir), "--fidelity-pairs", "0"])
    assert r.exit_code == 0, r.output
    assert "gt_error_bound (mm): median" in r.output and "bound covers the true error" in r.output
