import hashlib

import numpy as np
import pytest
from click.testing import CliRunner

from mmflow_data.cli import main
from mmflow_data.io import OutputError
from mmflow_data.mmbody import MmBodyRoot
from mmflow_data.synth import SynthConfig, synthesize
from mmflow_data.synth.body import load_smplx
from mmflow_data.synth.radar import POWER_STEP_DB, RANGE_STEP_M, U_STEP, VELOCITY_STEP_MPS, W_STEP
from mmflow_data.synth.write import MODEL_FILE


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
        assert {k: z[k].shape for k in z.files} == {"pose": (69,), "pose_hand": (90,), "shape": (16,),
                                                  "vertices": (10475, 3), "joints": (55, 3)}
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
    import torch

    m = load_smplx(synth_root / MODEL_FILE)
    out = m(betas=torch.zeros(1, 16), return_verts=True)
    assert out.vertices.shape == (1, 10475, 3)
    tall = m(betas=torch.tensor([[2.0] + [0] * 15]), return_verts=True).vertices
    height = lambda v: float(v[0, :, 1].max() - v[0, :, 1].min())  # noqa: E731
    assert height(tall) > 1.05 * height(out.vertices)  # beta 0 carries height


def test_deterministic_and_refuses_non_empty(tmp_path):
    cfg = SynthConfig(train_sequences=1, test_scenes=(), frames=2, seed=11)
    synthesize(tmp_path / "a", cfg, progress=False)
    synthesize(tmp_path / "b", cfg, progress=False)
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    with pytest.raises(OutputError, match="not empty"):
        synthesize(tmp_path / "a", cfg, progress=False)
    synthesize(tmp_path / "a", SynthConfig(train_sequences=1, test_scenes=(), frames=2, seed=12),
               progress=False, overwrite=True)
    assert _digest(tmp_path / "a") != _digest(tmp_path / "b")


def test_cli_synth_then_validate(tmp_path):
    out = tmp_path / "raw"
    r = CliRunner().invoke(main, ["synth", str(out), "--sequences", "1", "--test-scenes", "lab2", "--frames", "3"])
    assert r.exit_code == 0, r.output
    assert "frames/s" in r.output
    v = CliRunner().invoke(main, ["validate", str(out)])
    assert v.exit_code == 0 and "test/lab2/sequence_0" in v.output and "4 valid pairs" in v.output
    again = CliRunner().invoke(main, ["synth", str(out), "--frames", "3"])
    assert again.exit_code != 0 and "--overwrite" in again.output
