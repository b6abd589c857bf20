"""The speed benchmark: its quick run, its allocator pins and its GPU suite without a GPU."""

import json
import os

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from pipelines.bench_speed.run import main as bench_speed
from tests.conftest import one_line_error


def test_bench_pins_both_allocator_thresholds_and_prepare_runs_unpinned(monkeypatch):
    """The harness pins glibc's mmap threshold and, with it, the trim threshold (pinning
    the first alone leaves the second at 128 KiB, a state no unpinned process is in); the
    prepare rows' fresh process runs with glibc's own policy, as ``mmflow prepare`` does."""
    from pipelines.bench_speed import harness as bs

    for name in bs.MALLOC_PINS:  # set, then removed: the teardown restores what was there
        monkeypatch.setenv(name, "0")
        monkeypatch.delenv(name)
    monkeypatch.setenv("OMP_NUM_THREADS", os.environ.get("OMP_NUM_THREADS", "1"))
    threads = torch.get_num_threads()
    try:
        pinned = bs.pin_process()
    finally:
        torch.set_num_threads(threads)
    assert pinned["trim_threshold_bytes"] == 2 * pinned["mmap_threshold_bytes"] == 2 * bs.MMAP_THRESHOLD_BYTES
    names = ["MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"]
    assert bs.run_fresh("environment", *names) == [str(32 << 20), str(64 << 20)]
    assert bs.run_fresh("environment", *names, allocator_pinned=False) == [None, None]


@pytest.mark.slow
def test_bench_speed_quick_runs(tmp_path):

    r = CliRunner().invoke(bench_speed, ["--quick", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    rows = json.loads((tmp_path / "speed.json").read_text())["rows"]
    whats = " ".join(x["what"] for x in rows)
    for needle in (
        "cpp kernel",
        "compiled kernel",
        "eager kernel",
        "neighbour block",
        "DiFF inference",
        "FLOT",
        "training step",
        "run batches",
        "kNN",
        "C++ kernel",
        "prepare, 1 worker",
        "no truth sidecar",
        "prepare, 2 workers",
        "synth",
        "mmflow view page",
        "online prediction, tiny-t-causal, 1 ODE steps",
        "online prediction, tiny-t-causal with the hand-built track",
    ):
        assert needle in whats or needle in " ".join(str(x.get("against")) for x in rows)
    for r in (r for r in rows if r.get("ratio") is not None):
        assert np.isfinite(r["ratio"]), r
        if str(r.get("against", "")).startswith("target "):  # a rate against its target
            assert r["ratio"] == pytest.approx(r["pairs_per_s"] / float(r["against"].split()[1])), r
        elif r.get("against") == "target":  # a time against its target
            assert r["ratio"] == pytest.approx(r["median_ms"] / r["against_ms"]), r
    size = next(r for r in rows if "view page" in r["what"] and "file size" in r["what"])
    assert size["note"] == f"{size['size_mb']:.1f} MB (target <= 25 MB)"


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_the_gpu_speed_suite_without_a_gpu(tmp_path):

    one_line_error(
        CliRunner().invoke(bench_speed, ["--device", "cuda", "--out", str(tmp_path)]), "CUDA is not available"
    )
