"""diff_model.launch: torchrun's launcher, ending a failed distributed run in one line."""

import os
import subprocess
import sys

import pytest


def test_a_failed_distributed_run_ends_in_one_line_under_the_launcher(tmp_path):
    """Plain torchrun ends a failed rank in its own ChildFailedError traceback; the launcher
    in that one line, with the rank's status."""
    empty = tmp_path / "shards"
    empty.mkdir()
    launch = [sys.executable, "-m", "diff_model.launch", "--nproc_per_node", "2", "--master_port", "29543"]
    args = ["train", "--shards", str(empty), "--config", "tiny", "--out", str(tmp_path / "run"), "--device", "cpu"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(launch + args, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-3000:]
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("error: diff-model train: rank ") and "exited with status 2" in last, last
    assert sum(line.startswith("error:") and "index.json" in line for line in r.stderr.splitlines()) >= 1


def test_the_launcher_needs_a_distributed_command():
    from diff_model.launch import torchrun_argv

    assert torchrun_argv(["--nproc_per_node", "2", "train", "--out", "r"]) == [
        "--nproc_per_node", "2", "-m", "diff_model.cli", "train", "--out", "r"
    ]  # fmt: skip
    with pytest.raises(SystemExit, match="give torchrun's options, then one of train"):
        torchrun_argv(["--nproc_per_node", "2", "eval"])
