"""mmflow_data.shards: shard files and their index are checked, not trusted: every dataset's
dtype, shape and values, the frames table, the file's attributes, and the index against the files;
each fault is one line naming the file."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from diff_model.cli import main as dm
from mmflow_data.cli import main as mm
from mmflow_data.shards import ShardError, ShardFile, redo_reason
from tests.conftest import one_line_error, replace_dataset


@pytest.mark.parametrize(
    "name,make,needle",
    [
        ("points", lambda a: a.astype(np.int64), "dtype int64"),
        ("points", lambda a: a.astype(str).astype("S"), "dtype |S"),
        ("flow", lambda a: a[:, :2], "shape"),
        ("part", lambda a: a.astype(np.float32), "dtype float32"),
        ("frames/offset", lambda a: a[::-1].copy(), "non-decreasing"),
        ("frames/k", lambda a: a[::-1].copy(), "frames/k is not strictly increasing"),
        ("part", lambda a: np.full_like(a, 250), "part holds label 250, beyond its 20 classes"),
        ("label_margin_m", lambda a: np.full_like(a, np.nan), "label_margin_m holds NaN, inf or a negative"),
        ("gt_error_bound_m", lambda a: -np.abs(a) - 1, "gt_error_bound_m holds NaN, inf or a negative"),
        ("frames/present/flow", lambda a: a[:-1].copy(), "frames/present/flow has"),
        ("frames/present/flow", np.zeros_like, "a frame marked has_flow has no flow"),
        ("velocity", lambda a: np.full_like(a, np.inf), "velocity holds NaN or inf"),
        ("prior_doppler", lambda a: np.full_like(a, -np.inf), "prior_doppler holds NaN or inf"),
        ("flow_true", lambda a: np.full_like(a, np.nan), "flow_true holds NaN or inf"),
    ],
)
def test_shards_are_checked_against_the_schema(own_shards, tmp_path, name, make, needle):
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r") as f:
        data = make(f[name][()])
    replace_dataset(shard, name, data)
    one_line_error(CliRunner().invoke(mm, ["export", str(own_shards), str(tmp_path / "x")]), "sequence_0.h5", needle)


@pytest.mark.parametrize("fps", [float("nan"), 0.0, -30.0])
def test_a_shard_without_a_positive_frame_rate_is_refused_by_readers(own_shards, tmp_path, fps):
    """A NaN or 0 fps is refused, not read, exported and shown without a word."""
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r+") as f:
        f.attrs["fps"] = fps
    for runner, args in (
        (mm, ["export", str(own_shards), str(tmp_path / "x")]),
        (mm, ["view", str(shard), "--out", str(tmp_path / "v.html")]),
    ):
        one_line_error(CliRunner().invoke(runner, args), "sequence_0.h5", f"fps = {fps} is not a positive")


def test_a_shard_marked_incomplete_is_refused_by_readers(own_shards, tmp_path):
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r+") as f:
        f.attrs["complete"] = False
    one_line_error(
        CliRunner().invoke(mm, ["export", str(own_shards), str(tmp_path / "x")]), "sequence_0.h5", "incomplete"
    )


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
    one_line_error(
        CliRunner().invoke(mm, ["export", str(own_shards), str(tmp_path / "x")]),
        "sequence_0.h5",
        "split 'test'",
        "'train'",
    )


def _shorten(shard: Path, name: str, rows: int):
    with h5py.File(shard, "r+") as f:
        data = f[name][:rows]
        del f[name]
        f[name] = data


def test_short_datasets_are_refused_and_redone(synth_root, own_shards, tmp_path):
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    _shorten(shard, "flow", 10)
    with pytest.raises(Exception, match="dataset 'flow' has 10 rows"):
        ShardFile(shard)
    one_line_error(CliRunner().invoke(mm, ["export", str(own_shards), str(tmp_path / "dj")]), "flow", "10 rows")
    r = CliRunner().invoke(mm, ["prepare", str(synth_root), str(own_shards)])
    assert "redid the shard of train/sequence_0" in r.output and redo_reason(shard) is None


def test_a_missing_dataset_is_named_everywhere(synth_root, own_shards, run_dir, tmp_path):
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r+") as f:
        del f["flow"]
    for runner, args in (
        (mm, ["stats", str(own_shards)]),
        (mm, ["export", str(own_shards), str(tmp_path / "x")]),
        (dm, ["train", "--shards", str(own_shards), "--config", "tiny", "--out", str(tmp_path / "r")]),
        (dm, ["eval", "--shards", str(own_shards), "--ckpt", str(run_dir / "checkpoint.pt"), "--split", "train"]),
    ):
        one_line_error(CliRunner().invoke(runner, args), "dataset 'flow' is missing")
    r = CliRunner().invoke(mm, ["prepare", str(synth_root), str(own_shards)])
    assert r.exit_code == 0 and redo_reason(shard) is None


def test_a_group_in_a_datasets_place_counts_as_missing(own_shards):
    """A member of a field's name that is a group, not a dataset, is refused as the
    missing dataset (one line), not read as one."""
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r+") as f:
        del f["points"]
        f.create_group("points")
    with pytest.raises(ShardError, match="dataset 'points' is missing"):
        ShardFile(shard)
    assert redo_reason(shard) == "damaged shard: dataset 'points' is missing; re-run 'mmflow prepare'"


@pytest.mark.parametrize("content", [b"", b"\x89HDF garbage" * 50])
def test_garbage_shards_under_eval_and_inspect(own_shards, run_dir, content):
    shard = own_shards / "test" / "test" / "lab1" / "sequence_0.h5"
    shard.write_bytes(content)
    one_line_error(CliRunner().invoke(mm, ["inspect", str(shard), "--frame", "1"]), shard)
    one_line_error(
        CliRunner().invoke(dm, ["eval", "--shards", str(own_shards), "--ckpt", str(run_dir / "checkpoint.pt")]), shard
    )


@pytest.mark.parametrize("index", ["[1, 2]", '{"samples": [{"split": 3}]}', '{"samples": "x"}', "\xff\xfe"])
def test_bad_indexes(own_shards, tmp_path, index):
    (own_shards / "index.json").write_text(index, encoding="latin-1")
    for runner, args in (
        (mm, ["stats", str(own_shards)]),
        (mm, ["export", str(own_shards), str(tmp_path / "x")]),
        (dm, ["train", "--shards", str(own_shards), "--config", "tiny", "--out", str(tmp_path / "r")]),
    ):
        one_line_error(CliRunner().invoke(runner, args), "index.json")


INDEX_LIES = {
    "a point count": (lambda smp: smp.update(points=smp["points"] * 1000), "index.json gives pair"),
    "a negative count": (lambda smp: smp.update(points_next=-3), "index.json gives pair"),
    "a pair the file lacks": (lambda smp: smp.update(k=999), "index.json lists pair 999"),
}


@pytest.mark.parametrize("lie", sorted(INDEX_LIES))
def test_an_index_that_does_not_describe_its_files(own_shards, run_dir, tmp_path, lie):
    """Counts that lie are named, not read as "no samples with points in both frames"."""
    edit, needle = INDEX_LIES[lie]
    index = json.loads((own_shards / "index.json").read_text())
    for smp in index["samples"]:
        edit(smp)
        break
    (own_shards / "index.json").write_text(json.dumps(index))
    bad = own_shards / index["samples"][0]["file"]
    ckpt = str(run_dir / "checkpoint.pt")
    for runner, args in (
        (mm, ["stats", str(own_shards)]),
        (mm, ["export", str(own_shards), str(tmp_path / "x")]),
        (dm, ["eval", "--shards", str(own_shards), "--ckpt", ckpt, "--out", str(tmp_path / "e")]),
        (dm, ["predict", "--ckpt", ckpt, str(own_shards), "--out", str(tmp_path / "p.h5")]),
    ):
        one_line_error(CliRunner().invoke(runner, args), bad, needle, "re-run 'mmflow prepare'")
