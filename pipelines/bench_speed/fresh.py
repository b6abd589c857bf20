"""The rows that run in a new Python process: ``python -m pipelines.bench_speed.fresh CASE ARGS``
(ARGS a JSON list) prints the case's result as JSON. ``harness.run_fresh`` starts it."""

from __future__ import annotations

import json
import os
import sys


def inference(n: int, repeats: int) -> list[dict]:
    """The N = n inference rows with the default kernels."""
    # deferred: each case imports only what it runs, so the process starts with nothing else loaded
    from pipelines.bench_speed.cpu import bench_inference
    from pipelines.bench_speed.harness import kernels

    with kernels("auto"):
        return bench_inference([n], repeats)


def prepare_rates(tmp: str, repeats: int) -> dict:
    """``data.prepare_rates`` keyed 'raw|workers' (JSON keys are strings)."""
    # deferred: each case imports only what it runs, so the process starts with nothing else loaded
    from pipelines.bench_speed.data import prepare_rates as rates

    return {f"{raw}|{workers}": v for (raw, workers), v in rates(tmp, repeats).items()}


def peak_memory_unfused(n: int, warm_up_points: int) -> dict:
    """Peak resident memory (MiB) of paper-model inference at N = n through the code path
    CUDA runs (eager kernels), after a warm-up at ``warm_up_points``."""
    os.environ["MMFLOW_KERNELS"] = "eager"  # before the model's modules pick their kernels
    # deferred: after the kernel choice above, and only in this case's process
    import torch

    from diff_model.config import CONFIGS
    from diff_model.data.batch import PairBatch
    from diff_model.model.network import DiFF, sample_flow
    from pipelines.bench_speed.harness import peak_rss_mib

    torch.manual_seed(0)
    model = DiFF(CONFIGS["paper"].model).eval()

    def run(points: int) -> None:
        p = torch.randn(1, points, 3) * 0.3 + torch.tensor([0.0, 3.5, 0.0])
        f = torch.randn(1, points, 2)
        sample_flow(model, PairBatch(p, p + 0.01, f, f), torch.zeros(1, points, 3), 10)

    run(warm_up_points)
    return {"peak_mib": peak_rss_mib(lambda: run(n))}


def environment(*names: str) -> list[str | None]:
    """The values of environment variables as the new process sees them (the allocator pins)."""
    return [os.environ.get(name) for name in names]


#: The cases by name.
CASES = {f.__name__: f for f in (inference, prepare_rates, peak_memory_unfused, environment)}

if __name__ == "__main__":
    json.dump(CASES[sys.argv[1]](*json.loads(sys.argv[2])), sys.stdout)
