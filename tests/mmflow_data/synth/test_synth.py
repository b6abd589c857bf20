import hashlib
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from mmflow_data import skeleton as sk
from mmflow_data.annotate import parts_of_bones, skeleton_crop
from mmflow_data.cli import main
from mmflow_data.errors import UserError
from mmflow_data.files import OutputError
from mmflow_data.mmbody import MmBodyRoot
from mmflow_data.synth import RadarConfig, SynthConfig, synthesize
from mmflow_data.synth.body import load_smplx
from mmflow_data.synth.radar import (
    POWER_STEP_DB,
    RANGE_STEP_M,
    REAL_FRAME,
    U_STEP,
    VELOCITY_STEP_MPS,
    W_STEP,
    box_mesh,
    concatenate_meshes,
)
from mmflow_data.synth.write import MODEL_FILE, TEST_SCENE, VAL_SCENE, sequence_plan, validation_splits
from pipelines.demo.plan import DemoPlan
from tests.conftest import one_line_error


def _digest(root):
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_layout_shapes_dtypes(synth_root):
    mb = MmBodyRoot(synth_root)
    assert [s.seq_id for s in mb] == ["train/sequence_0", "train/sequence_1", "test/lab1/sequence_0"]
    s = mb.sequences[0]
    raw = np.load(s.radar_path(0))
    assert raw.dtype == np.float64 and raw.ndim == 2 and raw.shape[1] == 6
    assert np.array_equal(raw.astype(np.float32).astype(np.float64), raw)  # float32-exact
    with np.load(s.mesh_path(0)) as z:
        assert {k: z[k].shape for k in z.files} == {
            "pose": (69,),
            "pose_hand": (90,),
            "shape": (16,),
            "vertices": (10475, 3),
            "joints": (55, 3),
        }
        assert all(z[k].dtype == np.float64 for k in z.files)
    assert isinstance(s.calib()["kinect_master"]["R"], list)
    assert len(s.pairs()) == 7


def test_grid_quantisation_and_encoding(synth_root):
    f = MmBodyRoot(synth_root).sequences[1].radar(3)
    r = np.linalg.norm(f.xyz, axis=1)
    u, w = f.xyz[:, 0] / r, f.xyz[:, 2] / r
    assert np.abs(r / RANGE_STEP_M - np.round(r / RANGE_STEP_M)).max() < 1e-4
    assert np.abs(u / U_STEP - np.round(u / U_STEP)).max() < 1e-3
    assert np.abs(w / W_STEP - np.round(w / W_STEP)).max() < 1e-3
    v = f.velocity / VELOCITY_STEP_MPS
    assert np.abs(v - np.round(v)).max() < 1e-4
    zeros = f.velocity == 0
    assert zeros.any() and np.signbit(f.velocity[zeros]).all()  # zeros stored as -0.0
    p = f.power / POWER_STEP_DB
    assert np.abs(p - np.round(p)).max() < 1e-6 and f.power.min() >= 88 and f.power.max() <= 141
    assert np.all(f.raw[:, 3] < 2.36e-38) and f.rgb.dtype == np.uint8
    # colour is a monotone map of power: red grows with power
    assert np.corrcoef(f.power, f.rgb[:, 0].astype(float))[0, 1] > 0.5


def test_body_return_statistics(synth_root):
    s = MmBodyRoot(synth_root).sequences[0]
    truth = np.load(s.truth_path(2))
    n_body = truth["is_body"].sum()
    assert 200 < n_body < 1500
    assert 2000 < len(truth["is_body"]) < 12000
    assert truth["is_ghost"].sum() > 0
    assert np.all(truth["displacement"][~truth["is_body"]] == 0)


@pytest.mark.parametrize("seq", [0, 1, 2])
def test_doppler_matches_truth_radial_motion(synth_root, seq):
    s = MmBodyRoot(synth_root).sequences[seq]
    ok = total = 0
    for k in s.frames:
        f, t = s.radar(k), np.load(s.truth_path(k))
        body = t["is_body"]
        rhat = f.xyz[body] / np.linalg.norm(f.xyz[body], axis=1, keepdims=True)
        radial = np.einsum("nc,nc->n", t["displacement"][body], rhat)
        ok += np.sum(np.abs(f.velocity[body] / 30.0 - radial) <= VELOCITY_STEP_MPS / 30.0)
        total += body.sum()
    assert ok / total >= 0.95


def test_real_smplx_loads_the_model(synth_root):

    m = load_smplx(synth_root / MODEL_FILE)
    out = m(betas=torch.zeros(1, 16), return_verts=True)
    assert out.vertices.shape == (1, 10475, 3)
    tall = m(betas=torch.tensor([[2.0] + [0] * 15]), return_verts=True).vertices
    height = lambda v: float(v[0, :, 1].max() - v[0, :, 1].min())  # noqa: E731
    assert height(tall) > 1.05 * height(out.vertices)  # beta 0 carries height


@pytest.mark.slow
def test_deterministic_and_refuses_non_empty(tmp_path):
    cfg = SynthConfig(train_sequences=1, test_scenes=(), frames=2, seed=11)
    synthesize(tmp_path / "a", cfg, progress=False)
    synthesize(tmp_path / "b", cfg, progress=False)
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    with pytest.raises(OutputError, match="not empty"):
        synthesize(tmp_path / "a", cfg, progress=False)
    synthesize(
        tmp_path / "a",
        SynthConfig(train_sequences=1, test_scenes=(), frames=2, seed=12),
        progress=False,
        overwrite=True,
    )
    assert _digest(tmp_path / "a") != _digest(tmp_path / "b")


@pytest.mark.slow
def test_test_subjects_do_not_depend_on_the_training_data(tmp_path):
    """Roots that differ in train subjects and train frames share their test subjects byte for byte."""
    a = SynthConfig(train_sequences=1, test_scenes=("lab1", "lab2"), frames=2, test_frames=3, seed=5)
    b = SynthConfig(train_sequences=3, test_scenes=("lab1", "lab2"), frames=4, test_frames=3, seed=5)
    synthesize(tmp_path / "a", a, progress=False)
    synthesize(tmp_path / "b", b, progress=False)
    for scene in ("lab1", "lab2"):
        seq = f"test/{scene}/sequence_0"
        assert len(list((tmp_path / "a" / seq / "radar").iterdir())) == 3
        assert _digest(tmp_path / "a" / seq) == _digest(tmp_path / "b" / seq)
    assert _digest(tmp_path / "a/test/lab1") != _digest(tmp_path / "a/test/lab2")  # each scene its own people
    assert len(list((tmp_path / "b/train/sequence_2/radar").iterdir())) == 4


@pytest.mark.slow
def test_cli_synth_then_validate(tmp_path):
    out = tmp_path / "raw"
    r = CliRunner().invoke(main, ["synth", str(out), "--sequences", "1", "--test-scenes", "lab2", "--frames", "3"])
    assert r.exit_code == 0, r.output
    assert "frames/s" in r.output
    v = CliRunner().invoke(main, ["validate", str(out)])
    assert v.exit_code == 0 and "test/lab2/sequence_0" in v.output and "4 valid pairs" in v.output
    again = CliRunner().invoke(main, ["synth", str(out), "--frames", "3"])
    assert again.exit_code != 0 and "--overwrite" in again.output


def _calibration_stats(root):

    counts, per_cell, parts, powers = [], [], np.zeros(sk.NUM_PARTS), []
    for seq in MmBodyRoot(root):
        for k in seq.frames:
            r, m = seq.radar(k), seq.mesh(k)
            keep, bone, *_ = skeleton_crop(r.xyz, m.joints, 0.15)
            p = r.xyz[keep]
            rr = np.linalg.norm(p, axis=1)
            cells = set(zip(np.round(p[:, 0] / rr / U_STEP).astype(int), np.round(p[:, 2] / rr / W_STEP).astype(int)))
            counts.append(len(keep))
            per_cell.append(len(keep) / max(len(cells), 1))
            parts += np.bincount(parts_of_bones(bone)[0], minlength=sk.NUM_PARTS)
            powers.append(r.power)
    lower = sum(parts[sk.PART_NAMES.index(n)] for n in ("left_shin", "right_shin", "left_foot", "right_foot"))
    return np.median(counts), np.median(per_cell), lower / parts.sum(), np.concatenate(powers)


@pytest.mark.slow
def test_synthetic_radar_matches_the_real_frame(tmp_path):
    """The defaults against REAL_FRAME, the real mmBody frame's numbers, at its distance."""

    root = tmp_path / "calib"
    d = REAL_FRAME["subject_distance_m"]
    synthesize(
        root, SynthConfig(train_sequences=3, test_scenes=(), frames=8, seed=11, distance_m=(d, d + 0.1)), progress=False
    )
    returns, per_cell, lower_share, power = _calibration_stats(root)
    real = REAL_FRAME["body_returns_within_0.15m"]
    assert 0.85 * real <= returns <= 1.15 * real, returns
    per_cell_real = REAL_FRAME["returns_per_angle_cell"]
    assert 0.8 * per_cell_real <= per_cell <= 1.2 * per_cell_real, per_cell
    assert lower_share < 0.01  # the real frame: no shin or foot return at all
    on_grid = np.abs(power / POWER_STEP_DB - np.round(power / POWER_STEP_DB)) < 1e-3
    assert on_grid.all() and power.min() >= REAL_FRAME["power_min_db"] and power.max() <= REAL_FRAME["power_max_db"]


def test_real_frame_numbers_follow_the_reference_file():

    ref = Path(__file__).resolve().parents[4] / "shared" / "reference" / "mmbody_format.md"
    if not ref.is_file():
        pytest.skip("shared/reference/mmbody_format.md is not beside this checkout")
    text = ref.read_text()
    assert re.search(r"within 0\.15 m of all 54 bone segments \| (\d+)", text).group(1) == str(
        REAL_FRAME["body_returns_within_0.15m"]
    )
    assert f"occupy only {REAL_FRAME['occupied_angle_cells']} distinct (u, w) cells" in text
    assert f"{REAL_FRAME['power_min_db']} .. {REAL_FRAME['power_max_db']}" in text
    assert "left / right shin | **0 / 0**" in text and "left / right foot | **0 / 0**" in text


def test_a_box_mesh_is_closed_its_corners_exact_and_its_normals_out():
    size, centre = np.array([2.0, 0.1, 3.5]), np.array([-1.0, 4.0, 0.25])
    v, f = box_mesh(size, centre)
    corners = {tuple(centre + (np.array(s) * 2 - 1) * size / 2) for s in np.ndindex(2, 2, 2)}
    assert {tuple(x) for x in v} == corners and len(v) == 8 and f.shape == (12, 3)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    assert all(n == 2 for n in np.unique(edges, axis=0, return_counts=True)[1])  # every edge has two triangles
    normal = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.all(np.einsum("fc,fc->f", normal, v[f].mean(axis=1) - centre) > 0)  # wound outwards
    both_v, both_f = concatenate_meshes([(v, f), box_mesh(size, centre + 10.0)])
    assert (
        both_v.shape == (16, 3) and np.array_equal(both_f[12:], f + 8) and np.allclose(both_v[both_f[12:]], v[f] + 10)
    )


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--distance-m", "0", "0"], "--distance-m"),
        (["--fps", "0"], "--fps"),
        (["--power-noise-db", "-1"], "--power-noise-db"),
        (["--seed", "-1"], "--seed"),
    ],
)
def test_degenerate_synth_options(tmp_path, args, needle):
    one_line_error(
        CliRunner().invoke(main, ["synth", str(tmp_path / "r"), "--sequences", "1", "--frames", "2", *args]), needle
    )
    assert not (tmp_path / "r").exists() or not any((tmp_path / "r").rglob("*.npy"))


@pytest.mark.slow
def test_ideal_radar_emits_exact_hits(tmp_path):

    root = tmp_path / "ideal"
    synthesize(
        root,
        SynthConfig(train_sequences=1, test_scenes=(), frames=2, seed=1, radar=RadarConfig(ideal=True)),
        progress=False,
    )
    seq = MmBodyRoot(root).sequences[0]
    v = seq.radar(0).velocity
    truth = np.load(seq.truth_path(0))
    assert not truth["is_ghost"].any() and truth["is_body"].sum() > 500
    moving = np.abs(v) > 1e-3
    off_grid = np.abs(v[moving] / VELOCITY_STEP_MPS - np.round(v[moving] / VELOCITY_STEP_MPS)) > 0.01
    assert off_grid.mean() > 0.5  # exact velocities, not bins


def test_the_validation_convention_names_one_scene_and_keeps_subjects_by_place():
    """Every recipe validates on VAL_SCENE and tests on the other scenes; a subject's seed key
    follows its scene's place, so the study's reordered scenes keep their subjects."""
    cfg = SynthConfig(train_sequences=1, test_scenes=(VAL_SCENE, TEST_SCENE), test_sequences=1, frames=2)
    assert validation_splits(cfg) == {
        "train/sequence_0": "train",
        f"test/{VAL_SCENE}/sequence_0": "val",
        f"test/{TEST_SCENE}/sequence_0": "test",
    }
    keys = {seq: key for seq, key, _ in sequence_plan(cfg)}
    swapped = {seq: key for seq, key, _ in sequence_plan(replace(cfg, test_scenes=(TEST_SCENE, VAL_SCENE)))}
    assert keys[f"test/{VAL_SCENE}/sequence_0"] == swapped[f"test/{TEST_SCENE}/sequence_0"]
    with pytest.raises(UserError, match=f"the validation scene {VAL_SCENE} is missing"):
        validation_splits(replace(cfg, test_scenes=(TEST_SCENE,)))
    with pytest.raises(UserError, match=f"{VAL_SCENE} holds the validation subjects"):
        DemoPlan(test_scenes=(TEST_SCENE, VAL_SCENE))
