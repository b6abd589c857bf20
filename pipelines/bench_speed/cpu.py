"""The speed benchmark's CPU rows of the model's kernels and inference: the rational kernel,
the neighbour block, inference against FLOT (in this process and a fresh one), kNN and the
peak memory of the unfused neighbour block."""

from __future__ import annotations

import torch

from diff_model.config import CONFIGS
from diff_model.data.batch import PairBatch
from diff_model.model import kan
from diff_model.model.flot import FLOT
from diff_model.model.kernels import cpp_extension
from diff_model.model.neighbors import CHUNK, knn
from diff_model.model.network import DiFF, sample_flow
from pipelines.bench_speed.harness import kernels, median_time, run_fresh, timed_ratio, under, unfused_neighbours


def bench_rational(rows: int, repeats: int) -> list[dict]:

    x = torch.randn(rows, 64, requires_grad=True)
    r = kan.Rational(64)
    with torch.no_grad():
        r.w.fill_(0.5)
    g = torch.randn(rows, 64)

    def step(f):
        def run():
            y = f(x)
            torch.autograd.grad(y, [x] + ([p for p in r.parameters()] if f is not torch.nn.functional.gelu else []), g)

        return run

    out = []
    for backend in ("cpp", "compiled", "eager"):
        if backend == "cpp" and kan.cpp_extension() is None:
            out.append({"what": "rational fwd+bwd, cpp kernel", "note": "C++ extension could not be built here"})
            continue
        timed = timed_ratio(under(lambda b=backend: kernels(b), step(r)), step(torch.nn.functional.gelu), repeats)
        out.append(
            {
                "what": f"rational fwd+bwd ({rows}x64 float32), {backend} kernel",
                **timed,
                "against": "torch.nn.functional.gelu fwd+bwd",
                "target": "<= 1.2" if backend == "cpp" else "",
            }
        )
    return out


def bench_neighbour_block(repeats: int, batch: int = 16, n: int = 512, k: int = 24, width: int = 64) -> list[dict]:
    """The encoder's neighbour block (LayerNorm, rational, max over k) forward + backward:
    the fused C++ kernel against gather + LayerNorm + rational + max in plain PyTorch."""

    torch.manual_seed(0)
    layer = kan.KANLayer(width, width)
    centre = torch.randn(batch, n, width, requires_grad=True)
    ref = torch.randn(batch, n, width, requires_grad=True)
    idx = knn(torch.randn(batch, n, 3), torch.randn(batch, n, 3), k)
    g = torch.randn(batch, n, width)

    def run():
        y = layer.activate_max(centre, ref, idx)
        torch.autograd.grad(y, [centre, ref, *layer.norm.parameters(), *layer.act.parameters()], g)

    if kan.cpp_extension() is None:
        return [{"what": "neighbour block, cpp kernel", "note": "C++ extension could not be built here"}]
    with kernels("cpp"):
        timed = timed_ratio(run, under(unfused_neighbours, run), repeats)
    return [
        {
            "what": f"neighbour block LayerNorm-rational-max fwd+bwd ({batch}x{n}x{k}x{width}), fused cpp kernel",
            **timed,
            "against": "gather + LayerNorm + rational (cpp kernel) + max",
            "target": "(B, N, k, C) never built",
        }
    ]


def bench_inference(sizes, repeats: int, steps: int = 10) -> list[dict]:

    torch.manual_seed(0)
    diff = DiFF(CONFIGS["paper"].model).eval()
    flot = FLOT().eval()
    out = []
    for n in sizes:
        p1 = torch.randn(1, n, 3) * 0.3 + torch.tensor([0.0, 3.5, 0.0])
        p2 = p1 + 0.01 * torch.randn(1, n, 3)
        f = torch.randn(1, n, 2)
        s0 = torch.zeros(1, n, 3)
        pair = PairBatch(p1, p2, f, f)
        with torch.no_grad():  # interleaved, so that both see the same load on a shared machine
            timed = timed_ratio(
                lambda: sample_flow(diff, pair, s0, steps), lambda: flot(p1, p2), repeats * (3 if n <= 1024 else 1)
            )
        out.append(
            {
                "what": f"DiFF inference, paper model, N={n}, {steps} Euler steps, batch 1",
                **timed,
                "against": f"FLOT baseline, N={n}",
                "target": "<= 0.4 at N=512 (paper: 10.10 / 19.05 = 0.53)" if n == 512 else "",
            }
        )
    return out


def bench_inference_fresh_process(n: int, repeats: int) -> list[dict]:
    """The N=n inference row again in a new Python process. FLOT's (N, N) Sinkhorn
    temporaries are sensitive to the allocator: in a fresh process glibc hands each one
    new pages (page faults), later in a long process (here, after the big rational
    tensors) its raised mmap threshold serves them from the heap. Both states are real."""
    try:
        rows = run_fresh("inference", n, repeats)
    except RuntimeError as exc:
        return [{"what": f"DiFF inference N={n}, fresh process", "note": f"failed: {exc}"}]
    for r in rows:
        r["what"] += ", in a fresh process"
    return rows


def bench_knn(n: int, repeats: int) -> list[dict]:
    """kNN (k = 24) by chunked cdist + topk, and the C++ kernel against it, interleaved."""
    q = torch.randn(1, n, 3)
    search = lambda: knn(q, q, 24)  # noqa: E731
    eager = under(lambda: kernels("eager"), search)
    timed = None if cpp_extension() is None else timed_ratio(under(lambda: kernels("cpp"), search), eager, repeats)
    ref_ms = median_time(eager, repeats) * 1000 if timed is None else timed["against_ms"]
    block = min(n, CHUNK) * n * 4
    rows = [
        {
            "what": f"kNN k=24, N={n}, chunked cdist + topk (no C++)",
            "median_ms": ref_ms,
            "against": "",
            "ratio": None,
            "note": f"largest distance block {block / 2**20:.0f} MiB = one (min(N, {CHUNK}), N) float32 block",
        }
    ]
    if timed is not None:
        rows.append(
            {
                "what": f"kNN k=24, N={n}, C++ kernel",
                **timed,
                "against": "chunked cdist + topk",
                "note": f"no distance matrix: {n * 4 // 1024} KiB of distances per thread",
            }
        )
    return rows


#: Points of the small warm-up inference before a memory measurement: its temporaries are
#: far smaller than the measured run's, so they cannot hide its peak.
WARM_UP_POINTS = 64


def peak_memory_unfused(n: int = 4096) -> list[dict]:
    """Peak resident memory of DiFF inference (paper model, N = n, batch 1) through the
    code path CUDA runs (unfused neighbour block, cdist kNN, no C++ kernel), in a fresh
    process on the CPU (``peak_rss_mib``), after a warm-up run on ``WARM_UP_POINTS``
    points that sets up the libraries' one-time buffers and thread pools."""
    try:
        peak = run_fresh("peak_memory_unfused", n, WARM_UP_POINTS)["peak_mib"]
    except RuntimeError as exc:
        return [{"what": f"peak memory, inference N={n}", "note": f"failed: {exc}"}]
    k, c = 24, 128
    full = n * k * c * 4 / 2**20
    return [
        {
            "what": f"peak memory of DiFF inference, paper model, N={n}, the CUDA code path run on the CPU",
            "median_ms": None,
            "against": "",
            "ratio": None,
            "note": f"{peak:.0f} MiB above the model's baseline; one unblocked (N, k, C) float32 tensor would be "
            f"{full:.0f} MiB, blocks are at most 32 MiB",
        }
    ]
