"""The speed benchmark's data-side rows: ``mmflow prepare`` on one and two workers (in a
fresh process that keeps glibc's own allocator policy, as the command does) and
``mmflow synth``."""

from __future__ import annotations

import shutil
import statistics
import tempfile
import time
from pathlib import Path

from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.synth import SynthConfig, synthesize
from pipelines.bench_speed.harness import run_fresh


def prepare_rates(tmp: Path, repeats: int) -> dict:
    """Pairs/s of ``prepare`` on TMP/raw (1 and 2 workers) and TMP/raw_no_truth (1 worker),
    median of ``repeats`` runs each."""

    rates = {}
    for raw, workers in (("raw", 1), ("raw_no_truth", 1), ("raw", 2)):
        ts = []
        for rep in range(repeats):
            d = Path(tmp) / f"shards_{raw}_{workers}_{rep}"
            t = time.perf_counter()
            s = prepare(Path(tmp) / raw, d, PrepareConfig(), workers=workers, progress=False)
            ts.append(time.perf_counter() - t)
        rates[raw, workers] = s["pairs_written"] / statistics.median(ts)
    return rates


def prepare_rates_in_fresh_process(tmp: Path, repeats: int) -> dict:
    """``prepare_rates`` in a new Python process that imports only mmflow_data and keeps
    glibc's own allocator policy, as ``mmflow prepare`` runs: forking workers from this
    process, which holds torch and the models, costs more than the CLI ever pays."""
    rates = run_fresh("prepare_rates", str(tmp), repeats, allocator_pinned=False)
    return {(key.split("|")[0], int(key.split("|")[1])): v for key, v in rates.items()}


#: ``mmflow prepare``'s target on one worker with IO (pairs/s): a frame loads in about
#: 0.6 ms and crops in about 0.5 ms on a 2-core host, so about 1000/s is its limit.
PREPARE_TARGET_PAIRS_PER_S = 600


def bench_data(repeats: int, frames: int = 50, sequences: int = 6) -> list[dict]:

    out = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cfg = SynthConfig(train_sequences=sequences, test_scenes=(), frames=frames, seed=0)
        t = time.perf_counter()
        syn = synthesize(tmp / "raw", cfg, progress=False)
        t = time.perf_counter() - t
        out.append(
            {
                "what": f"mmflow synth, {sequences} sequences x {frames} frames, one process",
                "median_ms": t * 1000,
                "frames_per_s": syn["frames"] / t,
                "against": "target 20 frames/s per core",
                "ratio": None,
            }
        )
        # real mmBody has no truth/ sidecar: also time a copy without it
        shutil.copytree(tmp / "raw", tmp / "raw_no_truth", ignore=shutil.ignore_patterns("truth"))
        rates = prepare_rates_in_fresh_process(tmp, repeats)
        one = rates["raw", 1]
        out.append(
            {
                "what": "mmflow prepare, 1 worker, IO included (synthetic, with its truth sidecar)",
                "pairs_per_s": one,
                "against": f"target {PREPARE_TARGET_PAIRS_PER_S} pairs/s",
                "ratio": one / PREPARE_TARGET_PAIRS_PER_S,
            }
        )
        out.append(
            {
                "what": "mmflow prepare, 1 worker, IO included, no truth sidecar (as real mmBody)",
                "pairs_per_s": rates["raw_no_truth", 1],
                "against": f"target {PREPARE_TARGET_PAIRS_PER_S} pairs/s",
                "ratio": rates["raw_no_truth", 1] / PREPARE_TARGET_PAIRS_PER_S,
            }
        )
        out.append(
            {
                "what": "mmflow prepare, 2 workers",
                "pairs_per_s": rates["raw", 2],
                "against": "1 worker (scaling)",
                "target": ">= 1.8",
                "ratio": rates["raw", 2] / one,
            }
        )
    return out
