import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

# The data side (mmflow_data) is imported inside the fixtures and helpers below, not here:
# pytest-xdist's controller imports this file too and runs no test, and at module level
# mmflow_data's imports (scipy.spatial among them) cost it 1-2 s before it starts the workers.

os.environ.setdefault("OMP_NUM_THREADS", "2")
# tiny test tensors: the eager rational kernel; the compiled one is tested explicitly
os.environ.setdefault("MMFLOW_KERNELS", "eager")

#: The small synthetic root's config (``mmflow_data.synth.SynthConfig`` fields): 2 train and
#: 1 test sequence of 8 frames.
SMALL = dict(train_sequences=2, test_scenes=("lab1",), test_sequences=1, frames=8, seed=3)


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory):
    """A small synthetic mmBody root shared by the tests (read-only by convention)."""
    # deferred: the data side (the note at the top of this file)
    from mmflow_data.synth import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("synth") / "raw"
    synthesize(root, SynthConfig(**SMALL), progress=False)
    return root


def write_frame(seq_dir, k, n_points=50, rng=None, vertices=None, joints=None, pose=None):
    """Write one hand-made raw frame in the mmBody layout."""
    rng = rng or np.random.default_rng(k)
    (seq_dir / "radar").mkdir(parents=True, exist_ok=True)
    (seq_dir / "mesh").mkdir(parents=True, exist_ok=True)
    radar = rng.normal(size=(n_points, 6)).astype(np.float32).astype(np.float64)
    np.save(seq_dir / "radar" / f"frame_{k}.npy", radar)
    np.savez(
        seq_dir / "mesh" / f"frame_{k}.npz",
        pose=np.zeros(69) if pose is None else pose,
        pose_hand=np.zeros(90),
        shape=np.zeros(16),
        vertices=rng.normal(size=(10475, 3)) if vertices is None else vertices,
        joints=rng.normal(size=(55, 3)) if joints is None else joints,
    )
    (seq_dir / "calib.txt").write_text(repr({"kinect_master": {"R": np.eye(3).tolist(), "t": [0, 0, 0]}}) + "\n")
    return radar


@pytest.fixture(scope="session")
def shard_dir(synth_root, tmp_path_factory):
    """Shards of the small synthetic root (read-only by convention)."""

    # deferred: the data side (the note at the top of this file)
    from mmflow_data.prepare import PrepareConfig, prepare

    out = tmp_path_factory.mktemp("shards") / "shards"
    prepare(synth_root, out, PrepareConfig(), progress=False)
    return out


@pytest.fixture(scope="session")
def paper_shard_dir(synth_root, tmp_path_factory):
    """Shards of the small synthetic root under the paper's protocol: nearest-bone labels
    and each part's rigid transform (read-only by convention)."""

    # deferred: the data side (the note at the top of this file)
    from mmflow_data.annotate import PAPER_ANNOTATION
    from mmflow_data.prepare import PrepareConfig, prepare

    out = tmp_path_factory.mktemp("paper_shards") / "shards"
    prepare(synth_root, out, PrepareConfig(annotate=PAPER_ANNOTATION), progress=False)
    return out


def copy_raw_root(src: Path, dst: Path) -> Path:
    """A copy of a synthetic raw root whose 227 MB body model is a hard link to the
    original, the rest copied: a test that digests the copy still sees any change a
    command makes to the model's bytes, and a run writes 0.9 GB less (and deletes it)."""
    # deferred: the data side (the note at the top of this file)
    from mmflow_data.synth.write import MODEL_FILE

    model = (Path(src) / MODEL_FILE).resolve()

    def link_the_model(a, b):
        return os.link(a, b) if Path(a).resolve() == model else shutil.copy2(a, b)

    shutil.copytree(src, dst, copy_function=link_the_model)
    return dst


def link_body_model(src_root: Path, dst_root: Path) -> None:
    """Hard-link a synthetic root's body model into ``dst_root/body_model/``, where prepare
    finds the triangles of its default surface rule."""
    # deferred: the data side (the note at the top of this file)
    from mmflow_data.synth import procedural_body_model

    model, dst = procedural_body_model(src_root), procedural_body_model(dst_root)
    if not dst.exists():
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.link(model, dst)


def copy_sequence(src_root: Path, dst_root: Path, seq_id: str = "train/sequence_0") -> Path:
    """A raw root ``dst_root`` holding a copy of one sequence of ``src_root`` and a link to
    its body model; returns the copied sequence's folder."""
    seq = Path(dst_root) / seq_id
    shutil.copytree(Path(src_root) / seq_id, seq)
    link_body_model(src_root, dst_root)
    return seq


@pytest.fixture(scope="session")
def val_shards(shard_dir, tmp_path_factory):
    """A copy of ``shard_dir`` whose test subjects are the 'val' split: training may watch
    a validation split, never the test split (read-only by convention)."""
    import h5py  # deferred: the data side (the note at the top of this file)

    out = tmp_path_factory.mktemp("val_shards") / "shards"
    shutil.copytree(shard_dir, out)
    index = json.loads((out / "index.json").read_text())
    for sample in index["samples"]:
        sample["split"] = "val" if sample["split"] == "test" else sample["split"]
    index["splits"] = {
        s: sum(x["split"] == s for x in index["samples"]) for s in {x["split"] for x in index["samples"]}
    }
    (out / "index.json").write_text(json.dumps(index))
    for shard in (out / "test").rglob("*.h5"):
        with h5py.File(shard, "r+") as f:
            f.attrs["split"] = "val"
    return out


@pytest.fixture
def own_shards(shard_dir, tmp_path):
    """A test's own copy of ``shard_dir``, to damage or prepare again: the files that
    ``prepare`` writes from ``synth_root`` (deterministic), copied in milliseconds where
    preparing them again takes about 2 s."""
    out = tmp_path / "shards"
    shutil.copytree(shard_dir, out)
    return out


def forward_kinematics(local_pose, rest_joints, pelvis_world):
    """Posed joints (55, 3) and global rotations (55, 3, 3) of a rest skeleton (55, 3)
    under local axis-angle poses (55, 3), the pelvis placed at pelvis_world (3,)."""

    # deferred: the data side (the note at the top of this file)
    from mmflow_data import skeleton as sk

    R = sk.global_rotations(local_pose)
    rest = np.asarray(rest_joints, dtype=np.float64)
    J = np.empty_like(rest)
    J[0] = pelvis_world
    for j in range(1, sk.NUM_JOINTS):
        p = sk.PARENTS[j]
        J[j] = J[p] + R[p] @ (rest[j] - rest[p])
    return J, R


def apply_transform(T, points):
    """A (4, 4) rigid transform applied to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def crop_mask(points, joints, radius_m=0.15):
    """Mask (N,) of the skeleton crop (the rows ``skeleton_crop`` keeps)."""
    # deferred: the data side (the note at the top of this file)
    from mmflow_data.annotate import skeleton_crop

    mask = np.zeros(len(points), bool)
    mask[skeleton_crop(points, joints, radius_m)[0]] = True
    return mask


def torchrun_train(shards, config: dict, out, port: int, tmp_path):
    """``diff-model train`` under torchrun with 2 CPU processes (one thread each) and the
    config ``config`` (a dict written as JSON); the finished process."""

    cfg = tmp_path / "torchrun_cfg.json"
    cfg.write_text(json.dumps(config))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", str(port)]
        + train_module_args(shards, cfg, out)
        + ["--device", "cpu"],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def train_module_args(shards, config, out) -> list[str]:
    """``-m diff_model.cli train`` on ``shards`` with ``config`` (a name or a file) into ``out``."""
    return ["-m", "diff_model.cli", "train", "--shards", str(shards), "--config", str(config), "--out", str(out)]


def predict_args(ckpt, shard, frame: int, out=None) -> list[str]:
    """The arguments of ``diff-model predict`` for one frame of one shard file."""
    return ["predict", "--ckpt", str(ckpt), str(shard), "--frame", str(frame)] + (
        [] if out is None else ["--out", str(out)]
    )


def eval_args(shards, ckpt, out, *options: str) -> list[str]:
    """The arguments of ``diff-model eval`` of ``ckpt`` on ``shards`` into ``out``, then ``options``."""
    return ["eval", "--shards", str(shards), "--ckpt", str(ckpt), "--out", str(out), *options]


def count_encoder_rows(monkeypatch, model) -> list[int]:
    """The number of clouds of each call of ``model.encoder`` from now on (a list that grows)."""
    rows = []
    encoder = model.encoder.forward
    monkeypatch.setattr(model.encoder, "forward", lambda *a: rows.append(a[0].shape[0]) or encoder(*a))
    return rows


def assert_same_training_step(model, cfg, shared, naive) -> None:
    """The training loss (seed 3) of the batch ``shared`` (frames shared by pairs encoded
    once) and its parameter gradients equal those of ``naive``, the same pairs encoded one by one."""
    # deferred: conftest is imported by data-side tests too, which need no torch model
    import torch

    from diff_model.predict.methods import training_loss

    losses, grads = [], []
    for b in (shared, naive):
        model.zero_grad()
        loss = training_loss(model, b, cfg, torch.Generator().manual_seed(3))
        loss.backward()
        losses.append(loss.detach())
        grads.append([p.grad.clone() for p in model.parameters() if p.grad is not None])
    assert torch.allclose(losses[0], losses[1], rtol=1e-6, atol=0)
    assert all(torch.allclose(a, b, rtol=1e-5, atol=1e-10) for a, b in zip(*grads))


def one_line_error(result, *needles):
    """The result failed with exit status 2 and one 'error:' line holding the needles."""
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    assert "Traceback" not in result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, result.output
    for n in needles:
        assert str(n) in errors[0], (n, errors[0])
    return errors[0]


@pytest.fixture(scope="session")
def run_dir(shard_dir, tmp_path_factory):
    """A run of the tiny config (1 epoch, 4 samples) on ``shard_dir`` (read-only by convention)."""
    # deferred: the model side (the note at the top of this file)
    from diff_model.config import CONFIGS, RunOptions
    from diff_model.training.loop import train

    out = tmp_path_factory.mktemp("run") / "run"
    train(shard_dir, replace(CONFIGS["tiny"], epochs=1, max_train_samples=4), out, RunOptions(progress=False))
    return out


def replace_dataset(shard: Path, name: str, data) -> None:
    """Replace dataset ``name`` of a shard file with ``data``, keeping its attributes (a hand edit)."""
    # deferred: h5py with the data side (the note at the top of this file)
    import h5py

    with h5py.File(shard, "r+") as f:
        attrs = dict(f[name].attrs)
        del f[name]
        f[name] = data
        f[name].attrs.update(attrs)


#: A drawn figure's share of pixels that differ from its background (its most common colour):
#: an empty axes frame or a blank canvas has far fewer.
MIN_DRAWN_SHARE = 0.02


def assert_drawn_png(path: Path, min_side_px: int = 100) -> None:
    """``path`` decodes as a PNG at least ``min_side_px`` on each side, with something
    drawn on it: at least MIN_DRAWN_SHARE of its pixels differ from the background."""
    from PIL import Image

    with Image.open(path) as im:
        assert im.format == "PNG", f"{path}: {im.format}"
        rgb = np.asarray(im.convert("RGB")).reshape(-1, 3)
        width, height = im.size
    assert min(width, height) >= min_side_px, f"{path}: {width} x {height} px"
    colours, counts = np.unique(rgb, axis=0, return_counts=True)
    background = colours[np.argmax(counts)]
    drawn = float(np.any(rgb != background, axis=1).mean())
    assert drawn >= MIN_DRAWN_SHARE, f"{path}: only {drawn:.1%} of its pixels are drawn"


def assert_rerenders(results: Path, report: Path, text: str) -> None:
    """The renderer's command line (``python -m pipelines.report``) rebuilds ``report``
    from ``results`` alone, byte for byte: the report is removed first (where it exists),
    and must come back as ``text``, the report its run wrote or the committed one."""
    from click.testing import CliRunner

    from pipelines.report import main as render_main

    report.unlink(missing_ok=True)
    r = CliRunner().invoke(render_main, [str(results)])
    assert r.exit_code == 0, r.output
    assert report.read_text() == text
