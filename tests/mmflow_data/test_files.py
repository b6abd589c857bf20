"""mmflow_data.files, the output rule: no output is, holds or lies inside one of the
command's inputs, whatever the flags, judged by what paths point to (symlinks at the lock,
at a log, inside an input or on the way to a folder, hard links, bind mounts and '..').
Every case checks the exit status, the one line naming both paths, and that every input's
bytes and inode are unchanged."""

import os
import shutil
import subprocess
import sys
import zlib
from dataclasses import replace

import pytest
from click.testing import CliRunner

from diff_model.cli import main as dm
from diff_model.config import CONFIGS, RunOptions
from diff_model.training.loop import train
from mmflow_data.cli import main as mm
from mmflow_data.files import LOCK_FILE
from mmflow_data.shards import redo_reason
from tests.conftest import copy_raw_root, link_body_model, one_line_error, predict_args, train_module_args

TINY = replace(CONFIGS["tiny"], epochs=1, max_train_samples=4)


def snapshot(*roots) -> dict:
    """path -> (inode, size, CRC-32 of the bytes) of every file under ``roots`` (files
    themselves too): any change a command could make by mistake, a replaced file included.
    CRC-32 rather than a cryptographic hash: a raw root holds the 227 MB body model, and
    sha256 read it 3.5x slower."""
    out = {}
    for root in roots:
        files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
        for p in files:
            out[str(p)] = (p.stat().st_ino, p.stat().st_size, zlib.crc32(p.read_bytes()))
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
    from ('shards/../raw/x'): no command writes there, view, inspect, predict, export,
    eval and train included."""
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


@pytest.fixture
def copied(shard_dir, synth_root, tmp_path):
    """A raw root and its shards side by side in a folder P of this test's own."""
    copy_raw_root(synth_root, tmp_path / "P" / "raw")
    mm_run = CliRunner().invoke(mm, ["prepare", str(tmp_path / "P" / "raw"), str(tmp_path / "P" / "shards")])
    assert mm_run.exit_code == 0, mm_run.output
    return tmp_path / "P"


def test_export_never_deletes_the_shards_or_the_raw_data(copied):
    before = snapshot(copied)
    for dest in (copied, copied / "shards", copied / "shards" / "x", copied / "raw" / "train"):
        r = CliRunner().invoke(mm, ["export", str(copied / "shards"), str(dest), "--overwrite"])
        one_line_error(r, "refusing to", str(dest.resolve()))
    assert snapshot(copied) == before


def test_prepare_never_writes_into_a_raw_root_named_like_a_split(synth_root, tmp_path):
    nest = tmp_path / "nest"
    shutil.copytree(synth_root / "train", nest / "train" / "train")  # a raw root called 'train'
    link_body_model(synth_root, nest / "train")
    before = snapshot(nest)
    one_line_error(
        CliRunner().invoke(mm, ["prepare", str(nest / "train"), str(nest)]),
        "holds the input",
        str((nest / "train").resolve()),
    )
    split = tmp_path / "split.json"
    split.write_text('{"train/sequence_0": "raw", "train/sequence_1": "raw"}')
    copy_raw_root(synth_root, tmp_path / "Q" / "raw")
    one_line_error(
        CliRunner().invoke(mm, ["prepare", str(tmp_path / "Q" / "raw"), str(tmp_path / "Q"), "--split", str(split)]),
        "holds the input",
    )
    assert snapshot(nest) == before and sorted(p.name for p in (tmp_path / "Q").iterdir()) == ["raw"]


@pytest.mark.slow
def test_synth_never_deletes_the_body_model_it_was_given(synth_root, tmp_path):
    root = tmp_path / "R"
    shutil.copytree(synth_root, root)
    model = next((root / "body_model").glob("*.npz"))
    before = snapshot(model)
    r = CliRunner().invoke(
        mm, ["synth", str(root), "--overwrite", "--body-model", str(model), "--sequences", "1", "--frames", "2"]
    )
    one_line_error(r, "refusing to write", str(model.resolve()))
    assert snapshot(model) == before


def test_inspect_never_replaces_the_shard_or_its_index(copied):
    shard = copied / "shards" / "train" / "train" / "sequence_0.h5"
    before = snapshot(copied / "shards")
    one_line_error(
        CliRunner().invoke(mm, ["inspect", str(shard), "--animate", str(shard)]), "refusing to replace", str(shard)
    )
    one_line_error(
        CliRunner().invoke(
            mm, ["inspect", str(shard), "--frame", "1", "--plot", str(copied / "shards" / "index.json")]
        ),
        "refusing to write inside",
    )
    one_line_error(
        CliRunner().invoke(mm, ["inspect", str(shard), "--frame", "1", "--plot", str(copied / "shards" / "view.png")]),
        "refusing to write inside",
        str((copied / "shards").resolve()),
    )
    assert snapshot(copied / "shards") == before


def test_an_output_format_must_be_one_its_writer_makes(shard_dir, tmp_path):
    shard = shard_dir / "train" / "train" / "sequence_0.h5"
    one_line_error(
        CliRunner().invoke(mm, ["inspect", str(shard), "--animate", str(tmp_path / "a.avi")]), "a.avi", "GIF or MP4"
    )
    one_line_error(
        CliRunner().invoke(mm, ["inspect", str(shard), "--frame", "1", "--plot", str(tmp_path / "p.jpg")]),
        "p.jpg",
        ".png",
    )
    (tmp_path / "dir.png").mkdir()
    one_line_error(
        CliRunner().invoke(mm, ["inspect", str(shard), "--frame", "1", "--plot", str(tmp_path / "dir.png")]),
        "names a folder",
    )
    assert not (tmp_path / "a.avi").exists() and not (tmp_path / "p.jpg").exists()


@pytest.mark.slow
def test_predict_and_eval_never_replace_the_checkpoint_or_the_shards(shard_dir, tmp_path):
    run = tmp_path / "run"
    train(shard_dir, TINY, run, RunOptions(progress=False))
    ckpt = run / "checkpoint.pt"
    shard = shard_dir / "test" / "test" / "lab1" / "sequence_0.h5"
    if not shard.exists():
        shard = next((shard_dir / "test").rglob("*.h5"))
    before = snapshot(ckpt), snapshot(shard_dir)
    one_line_error(
        CliRunner().invoke(dm, predict_args(ckpt, shard, 0, ckpt)), "refusing to replace", str(ckpt.resolve())
    )
    one_line_error(
        CliRunner().invoke(dm, predict_args(ckpt, shard, 0, shard_dir / "p.npy")), "refusing to write inside"
    )
    one_line_error(
        CliRunner().invoke(
            dm, ["eval", "--shards", str(shard_dir), "--ckpt", str(ckpt), "--out", str(shard_dir / "eval")]
        ),
        "refusing to write inside",
    )
    one_line_error(
        CliRunner().invoke(dm, ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(shard_dir)]),
        "refusing to replace",
    )
    assert (snapshot(ckpt), snapshot(shard_dir)) == before


@pytest.mark.slow
def test_a_destination_that_is_a_folder_is_named_as_itself(shard_dir, tmp_path):
    run = tmp_path / "run"
    train(shard_dir, TINY, run, RunOptions(progress=False))
    shard = next((shard_dir / "test").rglob("*.h5"))
    (tmp_path / "p.npy").mkdir()
    err = one_line_error(
        CliRunner().invoke(dm, predict_args(run / "checkpoint.pt", shard, 0, tmp_path / "p.npy")), "p.npy", "folder"
    )
    assert ".tmp" not in err


@pytest.mark.slow
def test_unwritable_outputs(synth_root, own_shards, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    (ro / "file").write_text("x")
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    one_line_error(
        CliRunner().invoke(mm, ["inspect", str(shard), "--frame", "2", "--plot", str(ro / "file" / "p.png")]),
        ro / "file",
        "a file is in the way",
    )
    one_line_error(
        CliRunner().invoke(mm, ["inspect", str(shard), "--frame", "2", "--ply", str(ro / "file" / "c.ply")]),
        ro / "file",
        "a file is in the way",
    )
    one_line_error(
        CliRunner().invoke(
            dm, ["train", "--shards", str(own_shards), "--config", "tiny", "--out", str(ro / "file" / "run")]
        ),
        "file",
    )
    r = CliRunner().invoke(mm, ["synth", str(tmp_path / "s"), "--frames", "-5"])
    assert r.exit_code == 2 and "--frames" in r.output


SMALL_DISK_KIB = 200


@pytest.fixture
def small_disk(tmp_path):
    """A SMALL_DISK_KIB tmpfs mounted for the test (root only; skipped where it cannot be)."""
    if os.geteuid() != 0 or not shutil.which("mount"):
        pytest.skip("mounting a small tmpfs needs root")
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={SMALL_DISK_KIB}k", "tmpfs", str(mnt)]).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    yield mnt
    subprocess.run(["umount", str(mnt)])


def fill_disk(mnt, leave_kib: int):
    """Fill the small disk but ``leave_kib`` KiB."""
    free = shutil.disk_usage(mnt).free
    (mnt / "filler").write_bytes(b"\0" * max(0, free - (leave_kib << 10)))


def cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=timeout)


def assert_full_disk_line(r):
    """Exit 2 and one line saying the disk is full: no traceback, no crash."""
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "no space left on the device" in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert len([line for line in r.stderr.splitlines() if line.startswith("error:")]) == 1, r.stderr


@pytest.mark.slow
def test_a_full_disk_ends_prepare_in_one_line_and_the_next_command_refuses_the_folder(synth_root, small_disk):
    out = small_disk / "out"
    r = cli("mmflow_data.cli", "prepare", str(synth_root), str(out), timeout=120)
    assert_full_disk_line(r)
    assert not [p for p in out.rglob("*.h5") if redo_reason(p) is not None]
    assert not list(out.rglob("*.tmp"))
    for args in (
        train_module_args(out, "tiny", small_disk.parent / "run"),
        ["-m", "mmflow_data.cli", "stats", str(out)],
    ):
        r = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and "mmflow prepare did not finish writing this folder" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr


@pytest.mark.slow
def test_a_full_disk_ends_train_predict_and_export_in_one_line_keeping_nothing_half_written(
    shard_dir, run_dir, small_disk
):
    fill_disk(small_disk, 16)  # a checkpoint, a predictions file and an export do not fit
    before = snapshot(shard_dir, run_dir)
    assert_full_disk_line(cli(*train_module_args(shard_dir, "tiny", small_disk / "run")[1:]))
    assert not (small_disk / "run" / "checkpoint.pt").exists() and not list((small_disk / "run").glob("*.tmp"))
    predictions = small_disk / "p.h5"
    assert_full_disk_line(
        cli(
            "diff_model.cli",
            "predict",
            "--ckpt",
            str(run_dir / "checkpoint.pt"),
            str(shard_dir),
            "--out",
            str(predictions),
        )
    )
    assert not predictions.exists() and not list(small_disk.glob("*.tmp"))
    assert_full_disk_line(
        cli("mmflow_data.cli", "export", str(shard_dir), str(small_disk / "export"), "--format", "opensceneflow")
    )
    assert not (small_disk / "export" / "manifest.json").exists() and not list(small_disk.rglob("*.tmp"))
    assert snapshot(shard_dir, run_dir) == before


def test_an_output_name_too_long_for_its_temporary_file_is_named_itself(tmp_path):
    from mmflow_data.files import OutputError, atomic_write

    long = tmp_path / ("c" * 250 + ".h5")  # a file name the folder holds, but not with the temporary suffix
    with pytest.raises(OutputError, match=rf"{long.name}: its name is 253 bytes, more than the \d+ it may be here"):
        atomic_write(long, b"x")
    assert not list(tmp_path.iterdir())
    atomic_write(tmp_path / ("c" * 200 + ".h5"), b"x")


def test_atomic_write_flushes_the_file_before_its_rename_and_the_folder_after(tmp_path, monkeypatch):
    """Durable: a crash of the machine after the rename finds the new bytes on the device."""
    from mmflow_data import files

    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(
        os, "fsync", lambda fd: events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}"))) or real_fsync(fd)
    )
    monkeypatch.setattr(os, "replace", lambda a, b: events.append(("replace", str(b))) or real_replace(a, b))
    target = tmp_path / "index.json"
    files.atomic_write(target, {"a": 1})
    (fsync_file, tmp), (replace_, to), (fsync_folder, folder) = events
    assert (fsync_file, replace_, fsync_folder) == ("fsync", "replace", "fsync")
    assert tmp.startswith(str(target) + ".") and tmp.endswith(".tmp") and to == str(target) and folder == str(tmp_path)
    events.clear()
    monkeypatch.setattr(files, "DURABLE", False)
    files.atomic_write(target, {"a": 2})
    assert [e for e, _ in events] == ["replace"]
