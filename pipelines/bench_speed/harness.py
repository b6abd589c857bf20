"""The speed benchmark's harness: glibc allocator pinning, interleaved timing with ratios and their
spread, kernel and neighbour-block switches (``unittest.mock`` patches), fresh-process runs of a
named case (``fresh.py``) and peak resident memory."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from unittest import mock

import numpy as np
import torch

from diff_model.model import kan, neighbors

#: glibc's mmap threshold for the whole benchmark (bytes), set once at its start. Fixed, it
#: stops glibc from raising the threshold as big blocks are freed, so that a long process
#: and a fresh one allocate alike: FLOT's (N, N) Sinkhorn temporaries ran up to 1.5x slower
#: on fresh pages than from the heap. 32 MiB: above every temporary of the rows at N <= 1024,
#: and glibc's own ceiling for the threshold it raises (DEFAULT_MMAP_THRESHOLD_MAX, 64-bit).
MMAP_THRESHOLD_BYTES = 32 << 20


#: Pinning the mmap threshold also stops glibc from raising the trim threshold, which would
#: stay at 128 KiB: the top of the heap would go back to the kernel at every large free and
#: fault back in page by page at the next allocation, a state no process is in unpinned.
#: glibc's dynamic rule keeps it at twice the mmap threshold, and so does the pin.
TRIM_THRESHOLD_BYTES = 2 * MMAP_THRESHOLD_BYTES


#: glibc's mallopt parameter numbers of M_MMAP_THRESHOLD and M_TRIM_THRESHOLD (malloc.h).
M_MMAP_THRESHOLD, M_TRIM_THRESHOLD = -3, -1


#: The environment variables through which fresh processes' glibc reads the two pins.
MALLOC_PINS = {"MALLOC_MMAP_THRESHOLD_": MMAP_THRESHOLD_BYTES, "MALLOC_TRIM_THRESHOLD_": TRIM_THRESHOLD_BYTES}


def pin_process() -> dict:
    """Fix what a timing depends on besides the code, for this process and the fresh ones
    it starts: torch's and OpenMP's thread counts (the machine's cores) and glibc's mmap
    and trim thresholds (``MMAP_THRESHOLD_BYTES``, ``TRIM_THRESHOLD_BYTES``, where the C
    library is glibc). Returns the settings, for the report."""
    threads = os.cpu_count() or 1
    torch.set_num_threads(threads)
    os.environ["OMP_NUM_THREADS"] = str(threads)
    os.environ.update({name: str(value) for name, value in MALLOC_PINS.items()})  # the fresh processes' glibc
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        pinned = libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) and libc.mallopt(
            M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES
        )
    except (OSError, AttributeError):  # not glibc: the allocator keeps its own policy
        pinned = 0
    return {
        "threads": threads,
        "mmap_threshold_bytes": MMAP_THRESHOLD_BYTES if pinned else None,
        "trim_threshold_bytes": TRIM_THRESHOLD_BYTES if pinned else None,
    }


def interleaved_times(fns, repeats: int = 5, warmup: int = 2, sync=None) -> list[list[float]]:
    """Wall times (s) of several functions run in turn, repeat by repeat, so that each
    repeat's functions see the same machine load; ``sync`` (e.g. torch.cuda.synchronize)
    runs before each clock reading. Returns one list of ``repeats`` times per function."""
    sync = sync or (lambda: None)
    for _ in range(warmup):
        for fn in fns:
            fn()
    ts = [[] for _ in fns]
    for _ in range(repeats):
        for fn, t_list in zip(fns, ts):
            sync()
            t = time.perf_counter()
            fn()
            sync()
            t_list.append(time.perf_counter() - t)
    return ts


def median_times(fns, repeats: int = 5, warmup: int = 2, sync=None) -> list[float]:
    """The median of each function's ``interleaved_times``."""
    return [statistics.median(t) for t in interleaved_times(fns, repeats, warmup, sync)]


def timed_ratio(fn, against, repeats: int = 5, warmup: int = 2, sync=None) -> dict:
    """``fn`` against ``against``, interleaved: their median times (ms), the median of the
    per-repeat ratios and the ratios' interquartile range (``ratio_spread``), which says
    how far one run of the harness can be trusted."""
    t, ref = interleaved_times([fn, against], repeats, warmup, sync)
    return ratio_fields(t, ref)


def ratio_fields(t: list[float], ref: list[float]) -> dict:
    """The row fields of two interleaved lists of times (s): medians in ms, the median
    per-repeat ratio and its interquartile range."""
    ratios = [a / b for a, b in zip(t, ref)]
    q25, q75 = np.percentile(ratios, [25, 75])
    return {
        "median_ms": statistics.median(t) * 1000,
        "against_ms": statistics.median(ref) * 1000,
        "ratio": statistics.median(ratios),
        "ratio_spread": [float(q25), float(q75)],
    }


def kernels(choice: str):
    """``with kernels('eager'):`` runs the block with MMFLOW_KERNELS set, then restores it."""
    return mock.patch.dict(os.environ, {"MMFLOW_KERNELS": choice})


@contextlib.contextmanager
def unfused_neighbours():
    """``with unfused_neighbours():`` runs the block as the code stood before the fused
    kernels: the neighbour block as gather + LayerNorm + rational (C++ kernel) + max, and
    kNN by chunked cdist + topk. For the "against" column only."""
    with (
        mock.patch.object(kan.KANLayer, "activate_max", kan.KANLayer.activate_max_unfused),
        mock.patch.object(neighbors, "backend_for", lambda x: "eager"),
    ):
        yield


def median_time(fn, repeats: int = 5, warmup: int = 2) -> float:
    """Median wall time (s) of ``fn()`` over ``repeats`` runs after ``warmup`` runs."""
    return median_times([fn], repeats, warmup)[0]


def under(context, fn):
    """``fn`` run inside a fresh ``context()`` at every call (a kernel choice, the unfused
    neighbour block), so that two set-ups can be interleaved repeat by repeat."""

    def run():
        with context():
            return fn()

    return run


def run_fresh(case: str, *args, allocator_pinned: bool = True):
    """Run the row ``case`` of ``fresh.CASES`` with ``args`` in a new Python process at the
    repository root (``python -m pipelines.bench_speed.fresh``) and return the JSON it
    prints; RuntimeError with the end of its stderr when it fails. ``allocator_pinned``
    False: without ``pin_process``'s glibc pins, as a command the user starts runs."""

    env = dict(os.environ)
    if not allocator_pinned:
        for name in MALLOC_PINS:
            env.pop(name, None)
    cmd = [sys.executable, "-m", "pipelines.bench_speed.fresh", case, json.dumps(list(args))]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(__file__).resolve().parents[2], env=env)
    if res.returncode != 0:
        raise RuntimeError(res.stderr.strip()[-300:])
    return json.loads(res.stdout)


def current_rss_bytes() -> int:
    """This process's resident set size now (Linux's /proc/self/statm)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


#: How often ``peak_rss_mib`` samples the resident set (s): a temporary that lives for
#: less than this can be missed; the (N, k, C) blocks of inference at N = 4096 live for
#: milliseconds.
RSS_SAMPLE_INTERVAL_S = 0.0005


def peak_rss_mib(fn) -> float:
    """The highest resident set while ``fn()`` runs minus the one just before it, in MiB,
    sampled by a thread. A high-water mark such as ``ru_maxrss`` would hide a peak below
    an earlier one (importing torch sets a high one)."""
    start, peak, done = current_rss_bytes(), [0], threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], current_rss_bytes())
            time.sleep(RSS_SAMPLE_INTERVAL_S)

    thread = threading.Thread(target=sample)
    thread.start()
    try:
        fn()
    finally:
        done.set()
        thread.join()
    return max(0, max(peak[0], current_rss_bytes()) - start) / 2**20
