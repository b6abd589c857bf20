"""Hostile and careless input: each case gives correct output or one clear line and a
non-zero exit, runs nothing it loads, writes nothing outside its output folder, and
loses nothing."""

import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from diff_model.cli import main as dm
from diff_model.config import CONFIGS, RunOptions
from diff_model.training.loop import train
from mmflow_data.cli import main as mm
from mmflow_data.files import OutputError, OutputFolder
from mmflow_data.milliflow import import_milliflow
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.shards import ShardDataset, ShardFile, redo_reason
from mmflow_data.synth.milliflow_fixture import write_fixture
from pipelines.bench_speed.run import main as bench
from tests.conftest import one_line_error, train_module_args

TINY = replace(CONFIGS["tiny"], epochs=1, max_train_samples=4)


@pytest.mark.parametrize("name", ["../elsewhere", "/tmp/absolute_split", "a/../../b"])
def test_split_names_cannot_leave_the_output_folder(synth_root, tmp_path, name):
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train/sequence_0": name}))
    out = tmp_path / "out"
    r = CliRunner().invoke(mm, ["prepare", str(synth_root), str(out), "--split", str(split)])
    one_line_error(r, "split name", "relative")
    assert not (tmp_path / "elsewhere").exists() and not Path("/tmp/absolute_split").exists()
    assert not list(synth_root.rglob("*.h5")) and not list(synth_root.rglob("*.tmp"))


def test_milliflow_names_are_contained(tmp_path):

    with OutputFolder(tmp_path / "o") as out:
        with pytest.raises(OutputError, match="plain relative name"):
            out.path("train", "../../x.h5")
        assert out.path("train", "person/clip.h5") == (tmp_path / "o" / "train" / "person" / "clip.h5").resolve()


# ----------------------------------------------------------------------------- lost or wrong
def test_a_second_writer_is_refused_and_the_first_keeps_whole_shards(synth_root, tmp_path):
    out = tmp_path / "out"
    with OutputFolder(out, command="another prepare"):
        r = CliRunner().invoke(mm, ["prepare", str(synth_root), str(out)])
        one_line_error(r, out, "in use by another prepare")
    CliRunner().invoke(mm, ["prepare", str(synth_root), str(out)])
    assert all(redo_reason(p) is None for p in out.rglob("*.h5"))


@pytest.mark.slow
def test_two_prepare_processes_never_corrupt_a_shard(synth_root, tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "mmflow_data.cli", "prepare", str(synth_root), str(out)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=120) + (p.returncode,) for p in procs]
    codes = sorted(rc for *_, rc in results)
    assert codes in ([0, 0], [0, 2]), results  # both ran one after the other, or one was refused
    for _, err, rc in results:
        if rc == 2:
            assert "in use by mmflow prepare" in err and "Traceback" not in err
    shards = list(out.rglob("*.h5"))
    assert len(shards) == 3 and all(redo_reason(p) is None for p in shards)
    assert len(ShardDataset(out)) == 21 and not list(out.rglob("*.tmp"))


def test_nonfinite_radar_rows_are_dropped_and_counted(synth_root, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(synth_root / "train" / "sequence_0", raw / "train" / "sequence_0")
    f = raw / "train" / "sequence_0" / "radar" / "frame_2.npy"
    a = np.load(f)
    a[:5, 4] = np.inf
    a[5:8, 0] = np.nan
    np.save(f, a)
    r = CliRunner().invoke(mm, ["validate", str(raw)])
    assert r.exit_code == 0 and "8 radar rows with NaN or inf" in r.output
    out = tmp_path / "out"
    r = CliRunner().invoke(mm, ["prepare", str(raw), str(out)])
    assert r.exit_code == 0 and "dropped 8 radar rows" in r.output
    ds = ShardDataset(out)
    assert ds.attrs().nonfinite_rows_dropped == {"2": 8}
    for i in range(len(ds)):
        s = ds[i]
        assert all(np.isfinite(s[k]).all() for k in ("pc1", "pc2", "feat1", "feat2", "prior_doppler", "flow"))
        assert not set(s["raw_index"]) & set(range(8)) or s["k"] != 2


@pytest.mark.slow
def test_a_nonfinite_loss_stops_training_naming_the_samples(own_shards, tmp_path):
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r+") as f:  # finite, as readers require, but its square overflows
        f["prior_radial"][:] = 3e38
    with pytest.raises(Exception, match=r"non-finite loss .* train/sequence_0@\d"):
        train(
            own_shards,
            replace(TINY, max_train_samples=None, batch_size=16),
            tmp_path / "run",
            RunOptions(progress=False),
        )


def test_prepare_redoes_shards_of_another_config_and_says_so(synth_root, own_shards):
    r = CliRunner().invoke(mm, ["prepare", str(synth_root), str(own_shards), "--solver", "kabsch"])
    assert r.exit_code == 0 and r.output.count("made with another configuration") == 3
    assert ShardDataset(own_shards).attrs().solver == "kabsch"
    r = CliRunner().invoke(mm, ["prepare", str(synth_root), str(own_shards), "--solver", "kabsch"])
    assert "kept 3 complete shards" in r.output


def test_inspect_of_a_shard_uses_its_own_config(synth_root, tmp_path):
    out = tmp_path / "out"
    prepare(
        synth_root,
        out,
        PrepareConfig(annotate=replace(PrepareConfig().annotate, solver="kabsch", radius_m=0.3)),
        progress=False,
    )
    shard = out / "train" / "train" / "sequence_0.h5"
    sf = ShardFile(shard)
    n = sf.count(2)
    sf.close()
    r = CliRunner().invoke(mm, ["inspect", str(shard), "--frame", "2"])
    assert r.exit_code == 0 and f"{n} points, solver kabsch" in r.output
    r = CliRunner().invoke(mm, ["inspect", str(shard), "--frame", "2", "--solver", "kinematic"])
    assert "solver kinematic" in r.output  # an explicit option still wins


def test_a_split_file_naming_missing_sequences_is_an_error(synth_root, tmp_path):
    split = tmp_path / "s.json"
    split.write_text(json.dumps({"train/sequence_9": "train"}))
    one_line_error(
        CliRunner().invoke(mm, ["prepare", str(synth_root), str(tmp_path / "o"), "--split", str(split)]),
        "train/sequence_9",
    )


@pytest.mark.parametrize(
    "opt,value,needle",
    [
        ("--radius-m", "nan", "--radius-m"),
        ("--fps", "0", "--fps"),
        ("--radius-m", "-1", "--radius-m"),
        ("--doppler-scale", "0", "all-zero Doppler prior"),
        ("--doppler-scale", "-2", "--doppler-scale"),
    ],
)
def test_bad_annotation_options(synth_root, tmp_path, opt, value, needle):
    one_line_error(CliRunner().invoke(mm, ["prepare", str(synth_root), str(tmp_path / "o"), opt, value]), needle)


def test_eval_steps_must_be_positive(shard_dir, run_dir):
    for steps in ("0", "-2"):
        r = CliRunner().invoke(
            dm, ["eval", "--shards", str(shard_dir), "--ckpt", str(run_dir / "checkpoint.pt"), "--steps", steps]
        )
        assert r.exit_code == 2 and "--steps" in r.output and "Traceback" not in r.output


def test_doppler_check_without_doppler(shard_dir, tmp_path):

    mf = tmp_path / "mf"
    import_milliflow(write_fixture(shard_dir, tmp_path / "mfraw", max_points=30), mf, progress=False)
    one_line_error(CliRunner().invoke(mm, ["doppler-check", str(mf)]), "no Doppler")


def test_zero_padded_frame_names_are_read(synth_root, tmp_path):
    seq = tmp_path / "raw" / "train" / "sequence_0"
    shutil.copytree(synth_root / "train" / "sequence_0", seq)
    for sub, ext in (("radar", "npy"), ("mesh", "npz")):
        for p in (seq / sub).glob(f"frame_*.{ext}"):
            p.rename(p.with_name(f"frame_{int(p.stem[6:]):04d}.{ext}"))
    r = CliRunner().invoke(mm, ["validate", str(tmp_path / "raw"), "--json"])
    rep = json.loads(r.output)["sequences"][0]
    assert rep["frames"] == 8 and rep["pairs"] == 7 and not rep["errors"]
    s = prepare(tmp_path / "raw", tmp_path / "o", PrepareConfig(), progress=False)
    assert s["pairs_written"] == 7


def test_a_sequence_without_readable_frames_gets_no_shard(synth_root, tmp_path):
    seq = tmp_path / "raw" / "train" / "sequence_0"
    shutil.copytree(synth_root / "train" / "sequence_0", seq)
    for p in (seq / "radar").glob("*.npy"):
        p.write_bytes(b"broken")
    r = CliRunner().invoke(mm, ["prepare", str(tmp_path / "raw"), str(tmp_path / "o")])
    assert r.exit_code == 0 and "no shard written: no readable frame" in r.output
    assert not list((tmp_path / "o").rglob("*.h5"))


# ----------------------------------------------------------------------------- messages, not tracebacks
def test_export_errors(own_shards, tmp_path):
    one_line_error(CliRunner().invoke(mm, ["export", str(tmp_path), str(tmp_path / "d")]), "index.json")
    shard = own_shards / "train" / "train" / "sequence_1.h5"
    moved = shard.with_name("away.bin")
    shard.rename(moved)
    one_line_error(CliRunner().invoke(mm, ["export", str(own_shards), str(tmp_path / "d0")]), "sequence_1.h5")
    moved.rename(shard)
    dest_file = tmp_path / "dest.txt"
    dest_file.write_text("x")
    r = CliRunner().invoke(mm, ["export", str(own_shards), str(dest_file)])
    assert r.exit_code == 2 and "Traceback" not in r.output
    (own_shards / "index.json").write_text("{not json")
    one_line_error(CliRunner().invoke(mm, ["export", str(own_shards), str(tmp_path / "d2")]), "not valid JSON")


def test_export_refuses_a_non_empty_destination(own_shards, tmp_path):
    dest = tmp_path / "d"
    dest.mkdir()
    (dest / "mine.txt").write_text("keep me")
    one_line_error(CliRunner().invoke(mm, ["export", str(own_shards), str(dest)]), "not empty", "--overwrite")
    assert (dest / "mine.txt").read_text() == "keep me"
    assert CliRunner().invoke(mm, ["export", str(own_shards), str(dest), "--overwrite"]).exit_code == 0


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_on_a_machine_without_it(shard_dir, tmp_path):
    one_line_error(
        CliRunner().invoke(
            dm,
            ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(tmp_path / "r"), "--device", "cuda"],
        ),
        "CUDA is not available",
    )
    one_line_error(
        CliRunner().invoke(
            dm,
            ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(tmp_path / "r"), "--device", "tpu"],
        ),
        "--device",
    )


def test_a_nan_mesh_under_inspect(synth_root, tmp_path):
    seq = tmp_path / "raw" / "train" / "sequence_0"
    shutil.copytree(synth_root / "train" / "sequence_0", seq)
    m = dict(np.load(seq / "mesh" / "frame_3.npz"))
    m["vertices"][0] = np.nan
    np.savez(seq / "mesh" / "frame_3.npz", **m)
    one_line_error(CliRunner().invoke(mm, ["inspect", str(seq), "--frame", "3"]), "frame_3.npz", "NaN")


def test_deep_and_non_utf8_milliflow_files_are_skipped_by_name(shard_dir, tmp_path):

    root = write_fixture(shard_dir, tmp_path / "mf", max_points=20)
    clip = next(p for p in (root / "train").glob("*/*") if p.is_dir())
    (clip / "sample_900.json").write_text("[" * 100000 + "]" * 100000)
    (clip / "sample_901.json").write_bytes(b'{"pc1": "\xff\xfe"}')
    s = import_milliflow(root, tmp_path / "out", progress=False)
    skipped = {k: v for c in s["clips"] for k, v in c["skipped"].items()}
    assert "nested too deeply" in skipped["sample_900.json"] and "not UTF-8" in skipped["sample_901.json"]
    assert sum(s["splits"].values()) > 0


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


@pytest.mark.slow
@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("mount"), reason="mounting a small tmpfs needs root")
def test_a_full_disk_gives_one_line_and_keeps_nothing_half_written(synth_root, tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(mnt)]).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        r = subprocess.run(
            [sys.executable, "-m", "mmflow_data.cli", "prepare", str(synth_root), str(mnt / "out")],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 2, r.stderr[-2000:]
        assert "no space left on the device" in r.stderr and "Traceback" not in r.stderr
        assert not [p for p in (mnt / "out").rglob("*.h5") if redo_reason(p) is not None]
        assert not list((mnt / "out").rglob("*.tmp"))
        shutil.rmtree(mnt / "out")
        shards = tmp_path / "shards"
        prepare(synth_root, shards, PrepareConfig(), progress=False)
        (mnt / "filler").write_bytes(b"\0" * (190 << 10))  # leave about 10 KiB: a checkpoint does not fit
        r = subprocess.run(
            [sys.executable, *train_module_args(shards, "tiny", mnt / "run")],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert r.returncode == 2 and "no space left on the device" in r.stderr and "Traceback" not in r.stderr
        assert not (mnt / "run" / "checkpoint.pt").exists() and not list((mnt / "run").glob("*.tmp"))
    finally:
        subprocess.run(["umount", str(mnt)])


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_the_gpu_speed_suite_without_a_gpu(tmp_path):

    one_line_error(CliRunner().invoke(bench, ["--device", "cuda", "--out", str(tmp_path)]), "CUDA is not available")


def test_stats_names_a_shard_whose_raw_source_is_not_its_sequence(own_shards):
    shard = next(own_shards.rglob("sequence_0.h5"))
    for source in ("/", "relative/train/sequence_0", "/elsewhere/sequence_9"):
        with h5py.File(shard, "r+") as f:
            f.attrs["source_path"] = source
        one_line_error(CliRunner().invoke(mm, ["stats", str(own_shards), "--fidelity-pairs", "2"]), source)


def test_a_radar_frame_linked_to_itself(synth_root, tmp_path):
    """A link loop: prepare skips the frame and counts it, inspect and validate name it."""
    raw = tmp_path / "raw"
    shutil.copytree(synth_root / "train" / "sequence_0", raw / "train" / "sequence_0")
    frame = raw / "train" / "sequence_0" / "radar" / "frame_3.npy"
    frame.unlink()
    frame.symlink_to(frame)
    s = prepare(raw, tmp_path / "o", PrepareConfig(), progress=False)["sequences"][0]
    assert list(s["skipped"]) == ["3"] and "frame_3.npy" in s["skipped"]["3"], s
    one_line_error(CliRunner().invoke(mm, ["inspect", str(frame.parents[1]), "--frame", "3"]), "frame_3.npy")
    report = CliRunner().invoke(mm, ["validate", str(raw)])  # a report: the bad frame is one of its rows
    assert report.exit_code == 0 and "frame_3.npy: cannot read (Too many levels of symbolic links)" in report.output


def _with_open_file_limit(soft: int, hard: int):
    import resource

    return lambda: resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


def test_data_loader_workers_under_a_low_open_file_limit(shard_dir, tmp_path):
    """A hard limit of 20 is one line naming it (it used to be a worker's traceback, and a
    hang at 32); a soft limit of 20 under a high hard one is raised, and the run trains."""
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"name": "tiny", "epochs": 1, "max_train_samples": 4, "num_workers": 2}))
    outcomes = []
    for soft, hard, out in ((20, 20, tmp_path / "hard"), (20, 4096, tmp_path / "soft")):
        r = subprocess.run(
            [sys.executable, *train_module_args(shard_dir, cfg, out)],
            preexec_fn=_with_open_file_limit(soft, hard),
            capture_output=True,
            text=True,
            timeout=300,
        )
        outcomes.append((r.returncode, r.stderr))
    (code, err), (soft_code, soft_err) = outcomes
    assert code == 2 and "Traceback" not in err, err[-2000:]
    assert err.strip().splitlines()[-1].startswith("error: --num-workers 2: the open-file limit is 20"), err
    assert soft_code == 0 and (tmp_path / "soft" / "checkpoint.pt").is_file(), soft_err[-2000:]


def test_negative_frames_are_refused_by_the_option():
    for runner, args in (
        (mm, ["inspect", ".", "--frame", "-1"]),
        (dm, ["predict", "--ckpt", "c", ".", "--frame", "-1"]),
    ):
        r = CliRunner().invoke(runner, args)
        assert r.exit_code == 2 and "Invalid value for '--frame': -1 is not in the range x>=0" in r.output, r.output


def test_out_of_memory_says_how_much_was_asked_for():
    from mmflow_data.errors import expected_message

    try:
        np.empty((1 << 50,), np.float64)
    except MemoryError as exc:
        line = expected_message(exc)
    assert line.startswith("out of memory (Unable to allocate 8.00 PiB") and "fewer frames" in line, line
