"""Shards are checked against the schema and the index; options and configs that would
mislead or crash are one line each; a resume continues only the run it belongs to."""
import json
import shutil
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from diff_model.cli import main as dm
from diff_model.config import CONFIGS
from diff_model.evaluate import MAX_EVAL_POINTS, subsample_cloud
from diff_model.train import train
from mmflow_data.cli import main as mm
from mmflow_data.prepare import PrepareConfig, prepare
from tests.test_faults import one_line_error

TINY = replace(CONFIGS["tiny"], epochs=1, max_train_samples=4)


@pytest.fixture
def own_shards(synth_root, tmp_path):
    out = tmp_path / "shards"
    prepare(synth_root, out, PrepareConfig(), progress=False)
    return out


def _replace(shard: Path, name: str, data) -> None:
    with h5py.File(shard, "r+") as f:
        attrs = dict(f[name].attrs)
        del f[name]
        f[name] = data
        f[name].attrs.update(attrs)


@pytest.mark.parametrize("name,make,needle", [
    ("points", lambda a: a.astype(np.int64), "dtype int64"),
    ("points", lambda a: a.astype(str).astype("S"), "dtype |S"),
    ("flow", lambda a: a[:, :2], "shape"),
    ("part", lambda a: a.astype(np.float32), "dtype float32"),
    ("frames/offset", lambda a: a[::-1].copy(), "non-decreasing"),
])
def test_shards_are_checked_against_the_schema(own_shards, tmp_path, name, make, needle):
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r") as f:
        data = make(f[name][()])
    _replace(shard, name, data)
    one_line_error(CliRunner().invoke(mm, ["export", str(own_shards), str(tmp_path / "x")]), "sequence_0.h5", needle)


def test_the_index_and_the_files_must_agree(own_shards, tmp_path):
    index_path = own_shards / "index.json"
    index = json.loads(index_path.read_text())
    doubled = dict(index, samples=index["samples"] + index["samples"][:1])
    index_path.write_text(json.dumps(doubled))
    one_line_error(CliRunner().invoke(mm, ["stats", str(own_shards), "--fidelity-pairs", "0"]), "twice")
    index_path.write_text(json.dumps(index))
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r+") as f:
        f.attrs["split"] = "test"  # an edited attribute would move a train sequence into test
    one_line_error(CliRunner().invoke(mm, ["export", str(own_shards), str(tmp_path / "x")]), "sequence_0.h5",
                   "split 'test'", "'train'")


@pytest.mark.parametrize("cfg,needle", [({"name": "papr"}, "not a named config"), ({"n_points": 200000}, "at most"),
                                        ({"seed": -1}, "seed"), ({"seed": 10**23}, "seed")])
def test_configs_that_would_mislead_or_never_finish(shard_dir, tmp_path, cfg, needle):
    f = tmp_path / "c.json"
    f.write_text(json.dumps(cfg))
    one_line_error(CliRunner().invoke(dm, ["train", "--shards", str(shard_dir), "--config", str(f), "--out",
                                           str(tmp_path / "r")]), needle)


def test_a_huge_learning_rate_is_named_as_the_likely_cause(shard_dir, tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"name": "tiny", "lr": 1e300, "max_train_samples": 8}))
    one_line_error(CliRunner().invoke(dm, ["train", "--shards", str(shard_dir), "--config", str(f), "--out",
                                           str(tmp_path / "r")]), "lr = 1e+300", "likely cause")


def test_a_file_that_is_not_a_checkpoint_is_called_that(shard_dir, tmp_path):
    fake = tmp_path / "c.json"
    fake.write_text("{}")
    one_line_error(CliRunner().invoke(dm, ["eval", "--shards", str(shard_dir), "--ckpt", str(fake), "--out",
                                           str(tmp_path / "e")]), "not a checkpoint")


def test_resume_only_continues_its_own_data_and_weights(synth_root, shard_dir, tmp_path):
    run = tmp_path / "run"
    train(shard_dir, replace(CONFIGS["tiny"], epochs=1), run, progress=False)
    other = tmp_path / "other"
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train/sequence_0": "train", "test/lab1/sequence_0": "test"}))
    prepare(synth_root, other, PrepareConfig(split=str(split)), progress=False)
    one_line_error(CliRunner().invoke(dm, ["train", "--shards", str(other), "--config", "tiny", "--out", str(run),
                                           "--resume", "--epochs", "3"]), "other training data")
    import torch
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    state["model"] = {k: v[..., :1] if v.ndim else v for k, v in state["model"].items()}
    torch.save(state, run / "checkpoint.pt")
    one_line_error(CliRunner().invoke(dm, ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(run),
                                           "--resume", "--epochs", "3"]), "do not fit")


def test_evaluation_names_bad_pairs_and_bounds_huge_clouds(own_shards, tmp_path):
    run = tmp_path / "run"
    train(own_shards, TINY, run, progress=False)
    ckpt = run / "checkpoint.pt"
    no_flow = tmp_path / "no_flow"
    shutil.copytree(own_shards, no_flow)
    shard = next((own_shards / "test").rglob("*.h5"))
    with h5py.File(shard, "r") as f:
        points = f["points"][()]
    points[0, 0] = np.inf
    _replace(shard, "points", points)
    one_line_error(CliRunner().invoke(dm, ["eval", "--shards", str(own_shards), "--ckpt", str(ckpt), "--out",
                                           str(tmp_path / "e")]), "pc1 holds NaN or inf", "pair (0, 1)")
    with h5py.File(next((no_flow / "test").rglob("*.h5")), "r+") as f:
        f["flow_valid"][...] = False
    one_line_error(CliRunner().invoke(dm, ["eval", "--shards", str(no_flow), "--ckpt", str(ckpt), "--out",
                                           str(tmp_path / "e")]), "no pair of the test split has valid")
    rng = np.random.default_rng(0)
    n = MAX_EVAL_POINTS + 50
    big = {"k": 4, "pc1": rng.normal(size=(n, 3)), "flow": rng.normal(size=(n, 3)), "flow_valid": np.ones(n, bool),
           "feat1": rng.normal(size=(n, 2)), "pc2": rng.normal(size=(10, 3)), "feat2": rng.normal(size=(10, 2))}
    cut, was_cut = subsample_cloud(big)
    again, _ = subsample_cloud(big)
    assert was_cut and len(cut["pc1"]) == len(cut["flow"]) == MAX_EVAL_POINTS and len(cut["pc2"]) == 10
    assert np.array_equal(cut["pc1"], again["pc1"])  # seeded: every method sees the same rows
    rows = [np.flatnonzero((big["pc1"] == p).all(1))[0] for p in cut["pc1"][:20]]
    assert rows == sorted(rows) and np.array_equal(cut["flow"][:20], big["flow"][rows])


def test_predict_on_an_empty_crop(own_shards, tmp_path):
    run = tmp_path / "run"
    train(own_shards, TINY, run, progress=False)
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r+") as f:  # frame 0 holds no row: its rows become frame 1's
        off = f["frames/offset"][()]
        assert off[1] > 0
        off[1] = 0
        f["frames/offset"][...] = off
    one_line_error(CliRunner().invoke(dm, ["predict", "--ckpt", str(run / "checkpoint.pt"), str(shard), "--frame", "0",
                                           "--out", str(tmp_path / "p.npy")]), "empty crop")
    assert not (tmp_path / "p.npy").exists()


@pytest.mark.parametrize("args,needle", [(["--distance-m", "0", "0"], "--distance-m"), (["--fps", "0"], "--fps"),
                                         (["--power-noise-db", "-1"], "--power-noise-db"), (["--seed", "-1"], "--seed")])
def test_degenerate_synth_options(tmp_path, args, needle):
    one_line_error(CliRunner().invoke(mm, ["synth", str(tmp_path / "r"), "--sequences", "1", "--frames", "2", *args]),
                   needle)
    assert not (tmp_path / "r").exists() or not any((tmp_path / "r").rglob("*.npy"))


def test_stats_fidelity_pairs_below_zero(shard_dir):
    r = CliRunner().invoke(mm, ["stats", str(shard_dir), "--fidelity-pairs", "-1"])
    assert r.exit_code == 2 and "--fidelity-pairs" in r.output and "Traceback" not in r.output
