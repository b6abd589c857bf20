"""Shards are checked against the schema and the index; options and configs that would
mislead or crash are one line each; a resume continues only the run it belongs to."""

import json
import shutil
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from diff_model.cli import main as dm
from diff_model.config import CONFIGS, RunOptions
from diff_model.data.clouds import MAX_EVAL_POINTS, subsample_cloud
from diff_model.training.loop import train
from mmflow_data.cli import main as mm
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.shards import ALL_FIELDS, PART_FIELDS, ShardDataset, write_index
from tests.conftest import copy_raw_root, one_line_error, predict_args, replace_dataset, torchrun_train

TINY = replace(CONFIGS["tiny"], epochs=1, max_train_samples=4)


@pytest.mark.slow
def test_a_huge_learning_rate_is_named_before_training(shard_dir, tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"name": "tiny", "lr": 1e300, "max_train_samples": 8}))
    one_line_error(
        CliRunner().invoke(dm, ["train", "--shards", str(shard_dir), "--config", str(f), "--out", str(tmp_path / "r")]),
        "config field lr = 1e+300: must be at most 1.0",
    )
    assert not (tmp_path / "r" / "checkpoint.pt").exists()


def test_a_file_that_is_not_a_checkpoint_is_called_that(shard_dir, tmp_path):
    fake = tmp_path / "c.json"
    fake.write_text("{}")
    one_line_error(
        CliRunner().invoke(dm, ["eval", "--shards", str(shard_dir), "--ckpt", str(fake), "--out", str(tmp_path / "e")]),
        "not a checkpoint",
    )


@pytest.mark.slow
def test_resume_only_continues_its_own_data_and_weights(synth_root, shard_dir, tmp_path):
    run = tmp_path / "run"
    train(shard_dir, replace(CONFIGS["tiny"], epochs=1), run, RunOptions(progress=False))
    other = tmp_path / "other"
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train/sequence_0": "train", "test/lab1/sequence_0": "test"}))
    prepare(synth_root, other, PrepareConfig(split=str(split)), progress=False)
    one_line_error(
        CliRunner().invoke(
            dm, ["train", "--shards", str(other), "--config", "tiny", "--out", str(run), "--resume", "--epochs", "3"]
        ),
        "other training data",
    )
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    state["model"] = {k: v[..., :1] if v.ndim else v for k, v in state["model"].items()}
    torch.save(state, run / "checkpoint.pt")
    one_line_error(
        CliRunner().invoke(
            dm,
            ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(run), "--resume", "--epochs", "3"],
        ),
        "do not fit",
    )


@pytest.mark.slow
def test_evaluation_names_bad_pairs_and_bounds_huge_clouds(own_shards, tmp_path):
    run = tmp_path / "run"
    train(own_shards, TINY, run, RunOptions(progress=False))
    ckpt = run / "checkpoint.pt"
    no_flow = tmp_path / "no_flow"
    shutil.copytree(own_shards, no_flow)
    shard = next((own_shards / "test").rglob("*.h5"))
    with h5py.File(shard, "r") as f:
        points = f["points"][()]
    points[0, 0] = np.inf
    replace_dataset(shard, "points", points)
    one_line_error(
        CliRunner().invoke(
            dm, ["eval", "--shards", str(own_shards), "--ckpt", str(ckpt), "--out", str(tmp_path / "e")]
        ),
        shard,
        "frame 0: points holds NaN or inf",
    )
    with h5py.File(next((no_flow / "test").rglob("*.h5")), "r+") as f:
        f["flow_valid"][...] = False
    one_line_error(
        CliRunner().invoke(dm, ["eval", "--shards", str(no_flow), "--ckpt", str(ckpt), "--out", str(tmp_path / "e")]),
        "no pair of the test split has valid",
    )
    rng = np.random.default_rng(0)
    n = MAX_EVAL_POINTS + 50
    big = {
        "k": 4,
        "pc1": rng.normal(size=(n, 3)),
        "flow": rng.normal(size=(n, 3)),
        "flow_valid": np.ones(n, bool),
        "feat1": rng.normal(size=(n, 2)),
        "pc2": rng.normal(size=(10, 3)),
        "feat2": rng.normal(size=(10, 2)),
    }
    cut, was_cut = subsample_cloud(big)
    again, _ = subsample_cloud(big)
    assert was_cut and len(cut["pc1"]) == len(cut["flow"]) == MAX_EVAL_POINTS and len(cut["pc2"]) == 10
    assert np.array_equal(cut["pc1"], again["pc1"])  # seeded: every method sees the same rows
    rows = [np.flatnonzero((big["pc1"] == p).all(1))[0] for p in cut["pc1"][:20]]
    assert rows == sorted(rows) and np.array_equal(cut["flow"][:20], big["flow"][rows])


@pytest.mark.slow
def test_predict_on_an_empty_crop(own_shards, tmp_path):
    run = tmp_path / "run"
    train(own_shards, TINY, run, RunOptions(progress=False))
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r+") as f:  # frame 0 holds no row: its rows become frame 1's
        off = f["frames/offset"][()]
        assert off[1] > 0
        off[1] = 0
        f["frames/offset"][...] = off
    write_index(own_shards, sorted(own_shards.rglob("*.h5")))  # the index as prepare would write it
    one_line_error(
        CliRunner().invoke(dm, predict_args(run / "checkpoint.pt", shard, 0, tmp_path / "p.npy")), "empty crop"
    )
    assert not (tmp_path / "p.npy").exists()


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
        CliRunner().invoke(mm, ["synth", str(tmp_path / "r"), "--sequences", "1", "--frames", "2", *args]), needle
    )
    assert not (tmp_path / "r").exists() or not any((tmp_path / "r").rglob("*.npy"))


def test_stats_fidelity_pairs_below_zero(shard_dir):
    r = CliRunner().invoke(mm, ["stats", str(shard_dir), "--fidelity-pairs", "-1"])
    assert r.exit_code == 2 and "--fidelity-pairs" in r.output and "Traceback" not in r.output


def test_export_refuses_raw_rows_that_changed_since_prepare(synth_root, tmp_path):
    raw = copy_raw_root(synth_root, tmp_path / "raw")
    out = tmp_path / "shards"
    prepare(raw, out, PrepareConfig(), progress=False)
    f = raw / "train" / "sequence_0" / "radar" / "frame_0.npy"
    a = np.load(f)
    np.save(f, a[::-1].copy())  # the same file name, its rows in another order
    one_line_error(
        CliRunner().invoke(mm, ["export", str(out), str(tmp_path / "dj")]),
        "frame_0.npy",
        "no longer hold the shard's points",
        "--from-shards",
    )
    r = CliRunner().invoke(mm, ["export", str(out), str(tmp_path / "dj2"), "--from-shards"])
    assert r.exit_code == 0, r.output


def test_attributes_that_cannot_be_exported(own_shards, tmp_path):
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r+") as f:
        f.attrs["source_path"] = "/"
    r = CliRunner().invoke(mm, ["export", str(own_shards), str(tmp_path / "dj")])
    assert r.exit_code == 0, r.output  # no raw source to reread: the shard's own columns
    with h5py.File(shard, "r+") as f:
        f.attrs["fps"] = 0.0
    one_line_error(
        CliRunner().invoke(mm, ["export", str(own_shards), str(tmp_path / "osf"), "--format", "opensceneflow"]),
        "fps = 0",
        "sequence_0.h5",
    )


def test_milliflow_values_beyond_float32_and_clips_of_unnumbered_files(tmp_path):
    clip = tmp_path / "mf" / "train" / "p1" / "walk"
    clip.mkdir(parents=True)
    pc1 = [[0.0, 2.0, 0.0, 1.0, 0.0], [1e39, 2.0, 0.0, 1.0, 1.0]]
    (clip / "0.json").write_text(json.dumps({"pc1": pc1, "pc2": [[0, 2, 0, 1]], "gt": [r[:3] for r in pc1]}))
    (clip / "1.json").write_text(json.dumps({"pc1": pc1[:1], "pc2": [[0, 2, 0, 1]], "gt": [pc1[0][:3]]}))
    only = tmp_path / "mf" / "train" / "p2" / "arm"
    only.mkdir(parents=True)
    (only / "notes.json").write_text("{}")
    r = CliRunner().invoke(mm, ["import-milliflow", str(tmp_path / "mf"), str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    assert "beyond float32" in r.output and "p2/arm" in r.output and "0 samples" in r.output
    ds = ShardDataset(tmp_path / "out")
    assert len(ds) == 1 and np.isfinite(ds[0]["pc1"]).all()


def test_animation_of_empty_crops(own_shards, tmp_path):
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r+") as f:
        f["frames/offset"][...] = 0  # every frame holds no row
        n = len(f["frames/offset"]) - 1

    for name in (n for n in ALL_FIELDS if n not in PART_FIELDS):  # every per-point dataset
        with h5py.File(shard, "r") as f:
            if name not in f:
                continue
            empty = f[name][:0]
        replace_dataset(shard, name, empty)
    assert n > 0
    one_line_error(
        CliRunner().invoke(mm, ["inspect", str(shard), "--animate", str(tmp_path / "a.gif")]),
        "empty crop",
        "nothing to animate",
    )


@pytest.mark.slow
def test_a_nan_on_one_rank_stops_every_rank_with_one_line(shard_dir, tmp_path):
    """Under torchrun, the rank that meets a non-finite loss names its samples; the other
    stops with one line naming that rank, not with a gloo traceback."""

    shards = tmp_path / "shards"
    shutil.copytree(shard_dir, shards)
    train_pairs = ShardDataset(shards, "train").samples
    seed = CONFIGS["tiny"].seed
    perm = torch.randperm(len(train_pairs), generator=torch.Generator().manual_seed(seed)).tolist()
    first = {0: perm[0:4:2], 1: perm[1:4:2]}  # each rank's first batch of 2 (DistributedSampler, epoch 0)
    target = train_pairs[first[1][0]]
    frames_of_rank0 = {(train_pairs[i]["file"], train_pairs[i]["k"] + d) for i in first[0] for d in (0, 1)}
    assert (target["file"], target["k"]) not in frames_of_rank0
    with h5py.File(shards / target["file"], "r") as f:
        points, offset, ks = f["points"][()], f["frames/offset"][()], list(f["frames/k"][()])
    f_row = ks.index(target["k"])
    points[offset[f_row] : offset[f_row + 1]] = 3e38  # finite, but overflows: only rank 1's first batch meets it
    replace_dataset(shards / target["file"], "points", points)
    r = torchrun_train(shards, {"name": "tiny", "epochs": 1, "batch_size": 2}, tmp_path / "ddp", 29541, tmp_path)
    assert r.returncode != 0
    errors = [line for line in (r.stdout + r.stderr).splitlines() if line.startswith("error:")]
    assert len(errors) == 2, r.stderr[-3000:]
    assert any("non-finite loss" in e and "on rank 1" in e for e in errors)
    assert any("rank 1 hit a non-finite loss" in e and "rank 0 stops" in e for e in errors)
    assert "gloo" not in r.stderr.lower() and "connection closed by peer" not in r.stderr.lower()


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_float_options_refuse_values_that_are_not_finite(own_shards, tmp_path, value):
    r = CliRunner().invoke(mm, ["synth", str(tmp_path / "s"), "--dropout", value])
    assert r.exit_code == 2 and "Invalid value for '--dropout'" in r.output, r.output  # NaN passed click's range
    args = ["eval", "--shards", str(own_shards), "--ckpt", str(tmp_path / "c.pt"), "--spread-scale", value]
    r = CliRunner().invoke(dm, args)
    assert r.exit_code == 2 and "is not a finite number" in r.output, r.output
    assert not (tmp_path / "s").exists()
