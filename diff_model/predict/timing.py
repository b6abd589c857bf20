"""The wall-clock time of a prediction. CUDA runs asynchronously, so the clock is read
only after the device has finished what was queued."""

from __future__ import annotations

import time
from contextlib import contextmanager

import torch


def synchronize() -> None:
    """Wait for the GPU's queued work (a no-op without CUDA)."""
    if torch.cuda.is_available():
        torch.cuda.synchronize()


@contextmanager
def stopwatch():
    """``with stopwatch() as ms: ...`` then ``ms()``: the milliseconds the block took."""
    synchronize()
    start, took = time.perf_counter(), []
    yield lambda: took[0]
    synchronize()
    took.append((time.perf_counter() - start) * 1000.0)
