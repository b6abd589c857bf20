"""Reading only what can be read, storing only what float32 holds: FIFOs, devices and
links out of a sequence are skipped and counted in seconds; values beyond float32 are
dropped like NaN; ambiguous frame names are named; validate counts what prepare makes."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from mmflow_data.cli import main as mm
from mmflow_data.shards import ShardDataset, read_attrs, redo_reason
from tests.conftest import copy_sequence, one_line_error


@pytest.fixture
def raw(synth_root, tmp_path):
    """One train sequence of the synthetic root, copied: this test's own to break."""
    copy_sequence(synth_root, tmp_path / "raw")
    return tmp_path / "raw"


def _validate(raw) -> dict:
    r = CliRunner().invoke(mm, ["validate", str(raw), "--json"])
    assert r.exit_code == 0, r.output
    return json.loads(r.output)["sequences"][0]


def test_a_fifo_and_a_link_to_dev_zero_are_skipped_in_seconds(raw, tmp_path):
    radar = raw / "train" / "sequence_0" / "radar"
    (radar / "frame_3.npy").unlink()
    os.mkfifo(radar / "frame_3.npy")  # would block a reader forever
    (radar / "frame_5.npy").unlink()
    os.symlink("/dev/zero", radar / "frame_5.npy")  # would be read until memory runs out
    rep = _validate(raw)
    assert any("frame_3.npy" in e and "not a regular file" in e for e in rep["errors"])
    assert any("frame_5.npy" in e and "link out of the sequence folder" in e for e in rep["errors"])
    r = CliRunner().invoke(mm, ["prepare", str(raw), str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    assert "skipped frame 3" in r.output and "not a regular file" in r.output
    assert "skipped frame 5" in r.output and "link out of the sequence folder" in r.output
    s = json.loads((tmp_path / "out" / "prepare_summary.json").read_text())
    assert s["pairs_written"] == rep["pairs"] == 3  # frames 0-2 and 6-7 remain: pairs 0,1 and 6


def test_an_oversized_frame_is_skipped(raw, tmp_path):
    big = raw / "train" / "sequence_0" / "radar" / "frame_2.npy"
    with open(big, "r+b") as f:
        f.truncate(60_000_000)  # sparse: beyond any radar frame
    rep = _validate(raw)
    assert any("frame_2.npy" in e and "more than the" in e for e in rep["errors"])


def test_values_beyond_float32_are_dropped_like_nan(raw, tmp_path):
    f = raw / "train" / "sequence_0" / "radar" / "frame_2.npy"
    a = np.load(f)
    a[:3, 4] = 1e39  # finite in float64, inf in float32
    a[3:5, 5] = -1e39
    np.save(f, a)
    assert _validate(raw)["nonfinite_rows"] == {"2": 5}
    r = CliRunner().invoke(mm, ["prepare", str(raw), str(tmp_path / "out")])
    assert r.exit_code == 0 and "dropped 5 radar rows" in r.output
    ds = ShardDataset(tmp_path / "out")
    for i in range(len(ds)):
        s = ds[i]
        assert all(np.isfinite(s[k]).all() for k in ("pc1", "pc2", "feat1", "feat2", "prior_doppler", "flow"))


def test_a_mesh_far_out_of_float32_range_is_skipped_and_counted(raw, tmp_path):
    m = raw / "train" / "sequence_0" / "mesh" / "frame_4.npz"
    with np.load(m) as z:
        d = dict(z)
    d["vertices"] = d["vertices"] + 1e300
    d["joints"] = d["joints"] + 1e300
    np.savez(m, **d)
    r = CliRunner().invoke(mm, ["prepare", str(raw), str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    ds = ShardDataset(tmp_path / "out")
    pairs = [ds.samples[i]["k"] for i in range(len(ds)) if ds.samples[i]["sequence"] == "train/sequence_0"]
    assert 3 not in pairs and 4 not in pairs  # finite in float64, but pair (3, 4)'s flow would be inf
    for i in range(len(ds)):
        assert np.isfinite(ds[i]["flow"]).all() and np.isfinite(ds[i]["prior_radial"]).all()
    shard = next(p for p in (tmp_path / "out").rglob("sequence_0.h5") if "train" in p.parts)
    assert read_attrs(shard).skipped_frames == {"4": "mesh has NaN, inf or a position beyond 1000 m"}
    with h5py.File(shard) as f:
        assert np.isfinite(f["part_residual_mm"][()]).all()  # never inf, even for a part with no vertices
    validated = _validate(raw)  # train/sequence_0
    assert validated["invalid_frames"] == [4] and validated["pairs"] == len(pairs)  # what prepare made


def test_a_frame_named_twice_is_named_by_validate_and_refused_by_prepare(raw, tmp_path):
    radar = raw / "train" / "sequence_0" / "radar"
    shutil.copy(radar / "frame_1.npy", radar / "frame_01.npy")
    rep = _validate(raw)
    assert rep["duplicate_frames"] == {"1": ["radar/frame_1.npy", "radar/frame_01.npy"]}
    r = CliRunner().invoke(mm, ["validate", str(raw)])
    assert "frame 1 is named more than once" in r.output
    one_line_error(
        CliRunner().invoke(mm, ["prepare", str(raw), str(tmp_path / "out")]),
        "frame 1 is named more than once",
        "frame_01.npy",
        "--duplicate-frames unpadded",
    )
    r = CliRunner().invoke(mm, ["prepare", str(raw), str(tmp_path / "out"), "--duplicate-frames", "unpadded"])
    assert r.exit_code == 0, r.output


def test_validate_counts_the_pairs_that_prepare_makes(raw, tmp_path):
    (raw / "train" / "sequence_0" / "radar" / "frame_3.npy").write_bytes(b"not an npy")
    rep = _validate(raw)
    s = CliRunner().invoke(mm, ["prepare", str(raw), str(tmp_path / "out")])
    assert s.exit_code == 0
    written = json.loads((tmp_path / "out" / "prepare_summary.json").read_text())["pairs_written"]
    assert rep["pairs"] == written == 5


def test_a_short_truth_sidecar_costs_its_pair_the_truth_not_the_run(raw, tmp_path):
    t = raw / "train" / "sequence_0" / "truth" / "frame_2.npz"
    with np.load(t) as z:
        d = dict(z)
    d["displacement"] = d["displacement"][:3]
    np.savez(t, **d)
    r = CliRunner().invoke(mm, ["prepare", str(raw), str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    attrs = ShardDataset(tmp_path / "out").attrs()
    assert "2" in attrs.truth_unreadable and "displacement has 3 rows" in attrs.truth_unreadable["2"]


def test_a_rerun_that_leaves_a_sequence_no_shard_removes_it_from_the_index(synth_root, tmp_path):
    raw = tmp_path / "raw"
    for q in ("sequence_0", "sequence_1"):
        copy_sequence(synth_root, raw, f"train/{q}")
    out = tmp_path / "out"
    assert CliRunner().invoke(mm, ["prepare", str(raw), str(out)]).exit_code == 0
    for p in (raw / "train" / "sequence_1" / "radar").glob("*.npy"):
        p.write_bytes(b"broken")
    r = CliRunner().invoke(mm, ["prepare", str(raw), str(out), "--radius-m", "0.2"])
    assert r.exit_code == 0 and "removed the earlier shard of train/sequence_1" in r.output
    index = json.loads((out / "index.json").read_text())
    assert {s["sequence"] for s in index["samples"]} == {"train/sequence_0"}
    assert not (out / "train" / "train" / "sequence_1.h5").exists()


@pytest.mark.slow
def test_killing_prepare_leaves_its_workers_quiet(synth_root, tmp_path):
    """kill -9 of a `prepare --workers 2`: the workers end with their parent, printing no
    traceback into the closed pipe, and every shard left under its real name is whole."""

    raw = tmp_path / "raw"
    for q in ("sequence_0", "sequence_1"):  # long sequences (frames repeated), so that the kill finds them busy
        copy_sequence(synth_root, raw, f"train/{q}")
        for sub, ext in (("radar", "npy"), ("mesh", "npz")):
            for k in range(8, 200):
                shutil.copy(
                    raw / "train" / q / sub / f"frame_{k % 8}.{ext}", raw / "train" / q / sub / f"frame_{k}.{ext}"
                )
        shutil.rmtree(raw / "train" / q / "truth", ignore_errors=True)
    out = tmp_path / "out"
    p = subprocess.Popen(
        [sys.executable, "-m", "mmflow_data.cli", "prepare", str(raw), str(out), "--workers", "2"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    seen = b""
    deadline = time.monotonic() + 60
    while b"prepare:" not in seen and time.monotonic() < deadline:  # the pool has started
        seen += p.stderr.read1(256)
    assert p.poll() is None, "prepare ended before it could be killed at work"  # 400 pairs take about 1.4 s
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    rest = p.stderr.read()  # EOF only once every worker holding the pipe has ended
    assert b"Traceback" not in rest and b"BrokenPipeError" not in rest, rest[-2000:]
    for shard in out.rglob("*.h5"):
        assert redo_reason(shard) is None


def _run_cli(module: str, *args: str):
    """``python -m MODULE ARGS`` in a subprocess under a timeout, so that a read that blocks
    fails the test instead of hanging the suite."""
    cmd = [sys.executable, "-m", module, *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)


def test_a_split_file_that_is_a_fifo_or_a_device_is_one_line(synth_root, tmp_path):
    fifo = tmp_path / "split.json"
    os.mkfifo(fifo)
    for split, words in ((fifo, "not a regular file"), (Path("/dev/zero"), "not a regular file")):
        r = _run_cli("mmflow_data.cli", "prepare", str(synth_root), str(tmp_path / "out"), "--split", str(split))
        assert r.returncode == 2 and words in r.stderr and str(split) in r.stderr, r.stderr
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_a_milliflow_sample_that_is_a_fifo_or_a_device_is_skipped_and_counted(shard_dir, tmp_path):
    from mmflow_data.milliflow import import_milliflow
    from mmflow_data.synth.milliflow_fixture import write_fixture

    release = write_fixture(shard_dir, tmp_path / "milliflow", max_points=30)
    clip = next(p for p in (release / "train").glob("*/*") if p.is_dir())
    os.mkfifo(clip / "sample_900.json")
    (clip / "sample_901.json").symlink_to("/dev/zero")
    r = _run_cli("mmflow_data.cli", "import-milliflow", str(release), str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    summary = import_milliflow(release, tmp_path / "out2", progress=False)
    seq = f"{clip.parent.name}/{clip.name}"
    skipped = next(c for c in summary["clips"] if c["sequence"] == seq)["skipped"]
    assert {"sample_900.json", "sample_901.json"} <= set(skipped)
    assert all("not a regular file" in skipped[n] for n in ("sample_900.json", "sample_901.json"))


def test_a_milliflow_sample_over_the_bound_is_skipped_unparsed(shard_dir, tmp_path, monkeypatch):
    """The bound, lowered to 2 kB here, stands for 32 MiB: a sample past it is skipped and
    counted, and the clip's other samples are imported."""
    from mmflow_data import milliflow
    from mmflow_data.synth.milliflow_fixture import write_fixture

    release = write_fixture(shard_dir, tmp_path / "milliflow", max_points=30)
    clip = next(p for p in (release / "train").glob("*/*") if p.is_dir())
    big = sorted(clip.glob("*.json"))[0]
    data = json.loads(big.read_text())
    big.write_text(json.dumps(data) + " " * 4000)  # valid JSON, only larger
    parsed = []
    monkeypatch.setattr(milliflow, "MAX_SAMPLE_BYTES", 2000 + len(json.dumps(data)))
    monkeypatch.setattr(
        milliflow.json, "loads", lambda text: parsed.append(len(text)) or json.JSONDecoder().decode(text)
    )
    summary = milliflow.import_milliflow(release, tmp_path / "out", progress=False)
    counts = next(c for c in summary["clips"] if c["sequence"] == f"{clip.parent.name}/{clip.name}")
    assert list(counts["skipped"]) == [big.name] and "more than the" in counts["skipped"][big.name]
    assert counts["samples"] == len(list(clip.glob("*.json"))) - 1 and max(parsed) < 2000 + len(json.dumps(data))


def test_config_files_that_are_huge_deep_or_not_regular_are_one_line(tmp_path):
    from diff_model.config import ConfigError, load_config

    huge = tmp_path / "huge.json"
    huge.write_text(" " * (2 << 20) + "{}")
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    for path, words in ((huge, "more than the"), (deep, "nested too deeply")):
        with pytest.raises(ConfigError, match=words):
            load_config(str(path))
