"""The output rule judged by what paths point to: symlinks (at the lock, at a log, inside
an input, on the way to a folder), hard links, bind mounts and '..' never let a command
write into or delete an input. Every case checks the exit status, the one line, and that
every input's bytes and inode are unchanged."""

import hashlib
import os
import shutil
import subprocess

import pytest
from click.testing import CliRunner
from conftest import copy_raw_root

from diff_model.cli import main as dm
from mmflow_data.cli import main as mm
from mmflow_data.files import LOCK_FILE


def snapshot(*roots) -> dict:
    """path -> (inode, sha256) of every file under ``roots`` (files themselves too)."""
    out = {}
    for root in roots:
        files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
        for p in files:
            out[str(p)] = (p.stat().st_ino, hashlib.sha256(p.read_bytes()).hexdigest())
    return out


def refused(result, *words):
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and len(result.output.strip().splitlines()) == 1, result.output
    for w in words:
        assert w in result.output, result.output


@pytest.fixture
def raw(synth_root, tmp_path):
    return copy_raw_root(synth_root, tmp_path / "raw")


def test_a_lock_file_linked_to_an_input_is_never_written_through(raw, own_shards, tmp_path):
    calib = raw / "train" / "sequence_0" / "calib.txt"
    index = own_shards / "index.json"
    before = snapshot(calib, index)
    for cmd, out, target in (
        (["prepare", str(raw)], tmp_path / "p", calib),
        (["export", str(own_shards)], tmp_path / "e", index),
    ):
        out.mkdir()
        (out / LOCK_FILE).symlink_to(target)
        refused(
            CliRunner().invoke(
                mm, [cmd[0], cmd[1], str(out), *(["--format", "diff-json"] if cmd[0] == "export" else [])]
            ),
            "symbolic link",
        )
    fifo = tmp_path / "f"
    fifo.mkdir()
    os.mkfifo(fifo / LOCK_FILE)
    refused(CliRunner().invoke(mm, ["prepare", str(raw), str(fifo)]), str(fifo / LOCK_FILE), "FIFO")
    hard = tmp_path / "h"
    hard.mkdir()
    os.link(calib, hard / LOCK_FILE)
    refused(CliRunner().invoke(mm, ["prepare", str(raw), str(hard)]), "hard link")
    assert snapshot(calib, index) == before


def test_the_lock_file_is_removed_when_the_run_ends(own_shards, tmp_path):
    r = CliRunner().invoke(mm, ["export", str(own_shards), str(tmp_path / "e"), "--format", "diff-json"])
    assert r.exit_code == 0, r.output
    assert not (tmp_path / "e" / LOCK_FILE).exists() and (tmp_path / "e" / "manifest.json").exists()


@pytest.mark.slow
def test_a_metrics_log_linked_to_the_index_is_never_appended_to(own_shards, tmp_path):
    run = tmp_path / "run"
    args = ["train", "--shards", str(own_shards), "--config", "tiny", "--out", str(run), "--epochs", "1"]
    assert CliRunner().invoke(dm, args).exit_code == 0
    (run / "metrics.jsonl").unlink()
    (run / "metrics.jsonl").symlink_to(own_shards / "index.json")
    before = snapshot(own_shards)
    refused(CliRunner().invoke(dm, args[:-1] + ["2", "--resume"]), "metrics.jsonl", "symbolic link")
    assert snapshot(own_shards) == before


def test_export_overwrite_never_deletes_a_shard_that_the_input_links_into_the_destination(own_shards, tmp_path):
    dest = tmp_path / "dest"
    dest.mkdir()
    shard = next(own_shards.rglob("*.h5"))
    moved = dest / "lives_here.h5"
    shutil.move(shard, moved)
    shard.symlink_to(moved)
    before = snapshot(moved)
    args = ["export", str(own_shards), str(dest), "--format", "diff-json", "--overwrite"]
    refused(CliRunner().invoke(mm, args), "holds the input")
    assert snapshot(moved) == before


def test_predict_never_replaces_a_raw_frame_of_its_shards_source(own_shards, synth_root, tmp_path):
    from mmflow_data.shards import read_attrs

    shard = next((own_shards / "train").rglob("*.h5"))
    source = raw_copy = tmp_path / "raw_seq"
    shutil.copytree(read_attrs(shard).source_path, raw_copy)
    import h5py

    with h5py.File(shard, "a") as f:  # the shard now names the copy as its source
        f.attrs["source_path"] = str(source)
    frame = source / "radar" / "frame_1.npy"
    before = snapshot(source)
    args = ["predict", "--ckpt", str(tmp_path / "none.pt"), str(shard), "--frame", "1", "--out", str(frame)]
    refused(CliRunner().invoke(dm, args), "inside the input")
    assert snapshot(source) == before


def test_no_command_that_reads_shards_writes_into_the_raw_dataset_around_their_sequences(raw, tmp_path):
    """Not inside a sequence folder, but beside them in the raw root the shards were made
    from ('shards/../raw/x'): view, inspect and predict used to write there, and export,
    eval and train still did after the sequence folders became inputs."""
    from mmflow_data.prepare import PrepareConfig, prepare

    shards = tmp_path / "shards"
    prepare(raw, shards, PrepareConfig(), progress=False)
    shard = next((shards / "train").rglob("*.h5"))
    ckpt = str(tmp_path / "none.pt")
    there = shards / ".." / raw.name
    before = snapshot(raw)
    for runner, args in (
        (mm, ["view", str(shard), "--out", str(there / "v.html")]),
        (mm, ["inspect", str(shard), "--frame", "1", "--plot", str(there / "x.png")]),
        (mm, ["export", str(shards), str(there / "exp"), "--format", "diff-json"]),
        (dm, ["predict", "--ckpt", ckpt, str(shards), "--out", str(there / "p.h5")]),
        (dm, ["eval", "--shards", str(shards), "--ckpt", ckpt, "--out", str(there / "ev")]),
        (dm, ["train", "--shards", str(shards), "--config", "tiny", "--out", str(there / "run")]),
    ):
        refused(CliRunner().invoke(runner, args), "inside the input", str(raw))
    assert snapshot(raw) == before and sorted(p.name for p in raw.iterdir()) == ["body_model", "test", "train"]


def test_outputs_that_alias_inputs_by_hard_link_or_dotdot_are_refused(own_shards, tmp_path):
    index = own_shards / "index.json"
    before = snapshot(own_shards)
    os.link(index, tmp_path / "alias.h5")
    args = ["predict", "--ckpt", str(tmp_path / "none.pt"), str(own_shards), "--out", str(tmp_path / "alias.h5")]
    refused(CliRunner().invoke(dm, args), "is an input")
    dotted = own_shards / "train" / ".." / ".." / own_shards.name
    refused(CliRunner().invoke(mm, ["export", str(own_shards), str(dotted), "--format", "diff-json"]), "input")
    assert snapshot(own_shards) == before


def test_synth_removes_a_link_in_its_root_instead_of_writing_through_it(synth_root, tmp_path):
    other = copy_raw_root(synth_root, tmp_path / "other")
    out = tmp_path / "out"
    out.mkdir()
    (out / "train").symlink_to(other / "train")
    (out / "keep.txt").write_text("x")
    before = snapshot(other / "train")
    r = CliRunner().invoke(
        mm, ["synth", str(out), "--sequences", "1", "--frames", "2", "--test-sequences", "0", "--overwrite"]
    )
    assert r.exit_code == 0, r.output
    assert snapshot(other / "train") == before and not (out / "train").is_symlink()
    refused(CliRunner().invoke(mm, ["synth", str(tmp_path / "s"), "--test-scenes", "../../x"]), "--test-scenes")
    assert not (tmp_path.parent / "x").exists()


def test_prepare_never_writes_into_a_sequence_that_the_root_reaches_by_link(synth_root, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(synth_root / "train" / "sequence_0", elsewhere)
    raw = tmp_path / "raw"
    (raw / "train").mkdir(parents=True)
    shutil.copytree(synth_root / "body_model", raw / "body_model")
    (raw / "train" / "sequence_0").symlink_to(elsewhere)
    before = snapshot(elsewhere)
    refused(CliRunner().invoke(mm, ["prepare", str(raw), str(elsewhere / "out")]), "inside the input")
    assert snapshot(elsewhere) == before and not (elsewhere / "out").exists()


def test_a_bind_mount_of_an_input_counts_as_the_input(own_shards, tmp_path):
    mount = tmp_path / "mount"
    mount.mkdir()
    made = subprocess.run(["mount", "--bind", str(own_shards), str(mount)], capture_output=True)
    if made.returncode != 0:
        pytest.skip(f"cannot make a bind mount here: {made.stderr.decode().strip()[:80]}")
    try:
        before = snapshot(own_shards)
        args = ["export", str(own_shards), str(mount), "--format", "diff-json", "--overwrite"]
        refused(CliRunner().invoke(mm, args), "input")
        assert snapshot(own_shards) == before
    finally:
        subprocess.run(["umount", str(mount)], check=False)
