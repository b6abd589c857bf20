import os

import numpy as np
import pytest

os.environ.setdefault("OMP_NUM_THREADS", "2")
# tiny test tensors: the eager rational kernel; the compiled one is tested explicitly
os.environ.setdefault("MMFLOW_KERNELS", "eager")

from mmflow_data.synth import SynthConfig, synthesize  # noqa: E402

SMALL = SynthConfig(train_sequences=2, test_scenes=("lab1",), test_sequences=1, frames=8, seed=3)


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory):
    """A small synthetic mmBody root shared by the tests (read-only by convention)."""
    root = tmp_path_factory.mktemp("synth") / "raw"
    synthesize(root, SMALL, progress=False)
    return root


def write_frame(seq_dir, k, n_points=50, rng=None, vertices=None, joints=None, pose=None):
    """Write one hand-made raw frame in the mmBody layout."""
    rng = rng or np.random.default_rng(k)
    (seq_dir / "radar").mkdir(parents=True, exist_ok=True)
    (seq_dir / "mesh").mkdir(parents=True, exist_ok=True)
    radar = rng.normal(size=(n_points, 6)).astype(np.float32).astype(np.float64)
    np.save(seq_dir / "radar" / f"frame_{k}.npy", radar)
    np.savez(seq_dir / "mesh" / f"frame_{k}.npz",
             pose=np.zeros(69) if pose is None else pose, pose_hand=np.zeros(90), shape=np.zeros(16),
             vertices=rng.normal(size=(10475, 3)) if vertices is None else vertices,
             joints=rng.normal(size=(55, 3)) if joints is None else joints)
    (seq_dir / "calib.txt").write_text(repr({"kinect_master": {"R": np.eye(3).tolist(), "t": [0, 0, 0]}}) + "\n")
    return radar


@pytest.fixture(scope="session")
def shard_dir(synth_root, tmp_path_factory):
    """Shards of the small synthetic root (read-only by convention)."""
    from mmflow_data.prepare import PrepareConfig, prepare

    out = tmp_path_factory.mktemp("shards") / "shards"
    prepare(synth_root, out, PrepareConfig(), progress=False)
    return out
