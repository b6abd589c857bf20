"""Speed benchmark: every hot path timed side by side with what it is compared against.

    python -m pipelines.bench_speed --out pipelines/results

Each row: what was timed, the median of several runs after a warm-up, the comparison and
the ratio. Timings belong here, never in the test suite.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import click
import numpy as np
import torch

from diff_model import kan, neighbors
from diff_model.batch import PairBatch
from diff_model.config import CONFIGS
from diff_model.data import context_offsets
from diff_model.flot import FLOT
from diff_model.flow_matching import StartSpec, flow_matching_loss, sample_flow
from diff_model.kernels import cpp_extension
from diff_model.methods import build_model, model_loss, predictor_for
from diff_model.neighbors import CHUNK, knn
from diff_model.network import DiFF
from diff_model.train import _autocast, make_optimizer, resolve_device
from mmflow_data.errors import GuardedCommand
from mmflow_data.files import atomic_write
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.synth import SynthConfig, synthesize

from .report_blocks import machine_info, write_json


def median_times(fns, repeats: int = 5, warmup: int = 2, sync=None) -> list[float]:
    """Median wall times (s) of several functions run in turn, repeat by repeat; ``sync``
    (e.g. torch.cuda.synchronize) runs before each clock reading."""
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
    return [statistics.median(t) for t in ts]


class kernels:
    """``with kernels('eager'):`` runs the block with MMFLOW_KERNELS set, then restores it."""

    def __init__(self, choice: str):
        self.choice = choice

    def __enter__(self):
        self.saved = os.environ.get("MMFLOW_KERNELS")
        os.environ["MMFLOW_KERNELS"] = self.choice

    def __exit__(self, *exc):
        if self.saved is None:
            os.environ.pop("MMFLOW_KERNELS", None)
        else:
            os.environ["MMFLOW_KERNELS"] = self.saved


class unfused_neighbours:
    """``with unfused_neighbours():`` runs the block as the code stood before the fused
    kernels: the neighbour block as gather + LayerNorm + rational (C++ kernel) + max, and
    kNN by chunked cdist + topk. For the "against" column only."""

    def __enter__(self):

        self.saved = kan.KANLayer.activate_max, neighbors.backend_for
        kan.KANLayer.activate_max = kan.KANLayer.activate_max_unfused
        neighbors.backend_for = lambda x: "eager"

    def __exit__(self, *exc):

        kan.KANLayer.activate_max, neighbors.backend_for = self.saved


def median_time(fn, repeats: int = 5, warmup: int = 2) -> float:
    """Median wall time (s) of ``fn()`` over ``repeats`` runs after ``warmup`` runs."""
    return median_times([fn], repeats, warmup)[0]


def run_fresh(code: str):
    """Run ``code`` in a new Python process at the repository root and return the JSON it
    prints; RuntimeError with the end of its stderr when it fails."""

    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1]
    )
    if res.returncode != 0:
        raise RuntimeError(res.stderr.strip()[-300:])
    return json.loads(res.stdout)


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

    t_gelu = median_time(step(torch.nn.functional.gelu), repeats)
    out = []
    for backend in ("cpp", "compiled", "eager"):
        if backend == "cpp" and kan.cpp_extension() is None:
            out.append({"what": "rational fwd+bwd, cpp kernel", "note": "C++ extension could not be built here"})
            continue
        with kernels(backend):
            t = median_time(step(r), repeats)
        out.append(
            {
                "what": f"rational fwd+bwd ({rows}x64 float32), {backend} kernel",
                "median_ms": t * 1000,
                "against": "torch.nn.functional.gelu fwd+bwd",
                "against_ms": t_gelu * 1000,
                "ratio": t / t_gelu,
                "target": "<= 2.0",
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
        with unfused_neighbours():
            t_ref = median_time(run, repeats)
        t = median_time(run, repeats)
    return [
        {
            "what": f"neighbour block LayerNorm-rational-max fwd+bwd ({batch}x{n}x{k}x{width}), fused cpp kernel",
            "median_ms": t * 1000,
            "against": "gather + LayerNorm + rational (cpp kernel) + max",
            "against_ms": t_ref * 1000,
            "ratio": t / t_ref,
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
        with torch.no_grad():  # interleaved, so that both see the same load on a shared machine
            td, tf = median_times(
                [lambda: sample_flow(diff, PairBatch(p1, p2, f, f), s0, steps), lambda: flot(p1, p2)],
                repeats * (3 if n <= 1024 else 1),
            )
        out.append(
            {
                "what": f"DiFF inference, paper model, N={n}, {steps} Euler steps, batch 1",
                "median_ms": td * 1000,
                "against": f"FLOT baseline, N={n}",
                "against_ms": tf * 1000,
                "ratio": td / tf,
                "target": "<= 0.5 at N=512 (paper: 10.10 / 19.05 = 0.53)" if n == 512 else "",
            }
        )
    return out


def bench_inference_fresh_process(n: int, repeats: int) -> list[dict]:
    """The N=n inference row again in a new Python process. FLOT's (N, N) Sinkhorn
    temporaries are sensitive to the allocator: in a fresh process glibc hands each one
    new pages (page faults), later in a long process (here, after the big rational
    tensors) its raised mmap threshold serves them from the heap. Both states are real."""
    code = (
        "import json, sys; from pipelines.bench_speed import bench_inference, kernels\n"
        f"with kernels('auto'): rows = bench_inference([{n}], {repeats})\n"
        "json.dump(rows, sys.stdout)"
    )
    try:
        rows = run_fresh(code)
    except RuntimeError as exc:
        return [{"what": f"DiFF inference N={n}, fresh process", "note": f"failed: {exc}"}]
    for r in rows:
        r["what"] += ", in a fresh process"
    return rows


def random_pair_batch(batch: int, n_points: int, device="cpu") -> dict:
    """The fields of a random ``PairBatch`` (a body-sized blob 3.5 m from the radar, flows
    of about 1 cm) for timing training steps."""

    p1 = torch.randn(batch, n_points, 3, device=device) * 0.3 + torch.tensor([0.0, 3.5, 0.0], device=device)
    return {
        "pc1": p1,
        "pc2": p1 + 0.01 * torch.randn_like(p1),
        "feat1": torch.randn(batch, n_points, 2, device=device),
        "feat2": torch.randn(batch, n_points, 2, device=device),
        "flow": 0.01 * torch.randn_like(p1),
        "prior_radial": 0.01 * torch.randn_like(p1),
        "prior_doppler": 0.01 * torch.randn_like(p1),
        "flow_valid": torch.ones(batch, n_points, dtype=torch.bool, device=device),
    }


def training_step(
    n_points: int = 512, batch: int = 16, device: str = "cpu", amp: str = "off", compile_decoder: bool = False
):
    """One AdamW step of the paper model on a random batch, as a closure."""

    cfg = CONFIGS["paper"]
    torch.manual_seed(0)
    dev = torch.device(device)
    model = DiFF(cfg.model).to(dev)
    if compile_decoder:
        model.decoder.compile()
    opt = make_optimizer(model, cfg)
    b = PairBatch(**random_pair_batch(batch, n_points, dev))
    gen = torch.Generator(device=dev).manual_seed(0)
    autocast = _autocast(dev, amp)

    def step():
        with autocast:
            loss = flow_matching_loss(model, b, StartSpec.of(cfg), cfg.model.conditioning == "dynamic", gen)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def bench_training(repeats: int, n_points: int = 512, batch: int = 16) -> list[dict]:
    step = training_step(n_points, batch)
    t = median_time(step, repeats, warmup=1)
    with unfused_neighbours():
        t_ref = median_time(step, repeats, warmup=1)
    return [
        {
            "what": f"DiFF training step, paper model, N={n_points}, batch {batch}",
            "median_ms": t * 1000,
            "samples_per_s": batch / t,
            "against": f"same step, neighbour block unfused and kNN by cdist ({batch / t_ref:.1f} samples/s)",
            "against_ms": t_ref * 1000,
            "ratio": t / t_ref,
            "target": "report, then raise",
        }
    ]


def temporal_training_step(config: str, n_points: int, batch: int, runs: bool = False):
    """One AdamW step of a named config (two-frame or temporal) on a random batch of
    windows, as a closure: the temporal one also encodes its context frames. ``runs``: the
    batch is one run of consecutive pairs (``TrainConfig.run_batches``), whose shared
    frames carry one key, so that each is encoded once."""

    cfg = CONFIGS[config]
    torch.manual_seed(0)
    model, W = build_model(cfg), len(context_offsets(cfg.model.window_offsets))
    opt = make_optimizer(model, cfg)
    b = random_pair_batch(batch, n_points)
    if cfg.model.parts:
        b.update(
            part1=torch.randint(0, cfg.model.parts, (batch, n_points)),
            part2=torch.randint(0, cfg.model.parts, (batch, n_points)),
        )
    if W:
        b.update(
            win_pc=b["pc1"][:, None] + 0.01 * torch.randn(batch, W, n_points, 3),
            win_feat=torch.randn(batch, W, n_points, 2),
            win_valid=torch.ones(batch, W, dtype=torch.bool),
        )
    if W and runs:  # pair b is K = b: its frame K + o is frame b + o of one table
        offsets = torch.tensor(context_offsets(cfg.model.window_offsets))
        key = torch.arange(batch)[:, None] + offsets[None]
        table = key.unique()
        pcs = b["pc1"][:1] + 0.01 * torch.randn(len(table), n_points, 3)
        feats = torch.randn(len(table), n_points, 2)
        row = torch.searchsorted(table, key)
        b.update(win_pc=pcs[row], win_feat=feats[row], win_key=key)
    b = PairBatch(**b)
    gen = torch.Generator().manual_seed(0)

    def step():
        loss = model_loss(model, b, cfg, gen)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def synthetic_window_samples(frames: int, n: int, offsets) -> list[dict]:
    """Consecutive pair samples of one random sequence, each with its window, in order."""
    rng = np.random.default_rng(0)
    base = rng.normal(scale=0.3, size=(n, 3)) + [0.0, 3.5, 0.0]
    clouds = [(base + 0.005 * k + rng.normal(scale=0.002, size=(n, 3))).astype(np.float32) for k in range(frames)]
    feats = [rng.normal(size=(n, 2)).astype(np.float32) for _ in range(frames)]
    zeros = np.zeros((n, 3), np.float32)
    samples = []
    for k in range(max(0, -min(offsets)), frames - max(offsets)):
        window = {o: {"points": clouds[k + o], "feat": feats[k + o]} for o in offsets}
        samples.append(
            {
                "pc1": clouds[k],
                "pc2": clouds[k + 1],
                "feat1": feats[k],
                "feat2": feats[k + 1],
                "flow": zeros,
                "flow_valid": np.ones(n, bool),
                "prior_radial": zeros,
                "prior_doppler": zeros,
                "sequence": "s",
                "k": k,
                "window": window,
            }
        )
    return samples


def bench_temporal(repeats: int, n_points: int = 512, batch: int = 16, base: str = "paper") -> list[dict]:
    """The temporal models' training step and their inference per pair (a sequence's
    pairs in order, each context frame encoded once), each against the two-frame model,
    interleaved repeat by repeat."""

    rows = []
    names = [base, f"{base}-t-causal", f"{base}-t-centred"]
    closures = [temporal_training_step(c, n_points, batch) for c in names]
    closures += [temporal_training_step(c, n_points, batch, runs=True) for c in names[1:]]
    steps = median_times(closures, repeats, warmup=1)
    labels = [f"{name}, random pairs" for name in names[1:]] + [f"{name}, run batches" for name in names[1:]]
    for label, t in zip(labels, steps[1:]):
        rows.append(
            {
                "what": f"training step, {label}, N={n_points}, batch {batch}",
                "median_ms": t * 1000,
                "samples_per_s": batch / t,
                "against": f"{base} two-frame step",
                "ratio": t / steps[0],
            }
        )
    for name in names[1:]:
        preds = []
        for c in (base, name):
            cfg = CONFIGS[c]
            preds.append(predictor_for(build_model(cfg).eval(), cfg, "doppler"))
        samples = synthetic_window_samples(24, n_points, CONFIGS[name].model.window_offsets)
        t_two, t_t = median_times(
            [lambda p=p: [p.predict(s) for s in samples] for p in preds], max(2, repeats // 2), warmup=1
        )
        rows.append(
            {
                "what": f"inference per pair, {name}, N={n_points}, {len(samples)} consecutive pairs",
                "median_ms": t_t / len(samples) * 1000,
                "against": f"{base} two-frame model",
                "ratio": t_t / t_two,
            }
        )
    return rows


def bench_knn(n: int, repeats: int) -> list[dict]:

    q = torch.randn(1, n, 3)
    with kernels("eager"):
        t_ref = median_time(lambda: knn(q, q, 24), repeats)
    block = min(n, CHUNK) * n * 4
    rows = [
        {
            "what": f"kNN k=24, N={n}, chunked cdist + topk (no C++)",
            "median_ms": t_ref * 1000,
            "against": "",
            "ratio": None,
            "note": f"largest distance block {block / 2**20:.0f} MiB = one (min(N, {CHUNK}), N) float32 block",
        }
    ]
    if cpp_extension() is not None:
        with kernels("cpp"):
            t = median_time(lambda: knn(q, q, 24), repeats)
        rows.append(
            {
                "what": f"kNN k=24, N={n}, C++ kernel",
                "median_ms": t * 1000,
                "against": "chunked cdist + topk",
                "against_ms": t_ref * 1000,
                "ratio": t / t_ref,
                "note": f"no distance matrix: {n * 4 // 1024} KiB of distances per thread",
            }
        )
    return rows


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
    """``prepare_rates`` in a new Python process that imports only mmflow_data, as
    ``mmflow prepare`` runs: forking workers from this process, which holds torch and
    the models, costs more than the CLI ever pays."""
    code = (
        "import json, sys; from pipelines.bench_speed import prepare_rates\n"
        f"r = prepare_rates({str(tmp)!r}, {repeats})\n"
        "json.dump({f'{raw}|{w}': v for (raw, w), v in r.items()}, sys.stdout)"
    )
    return {(key.split("|")[0], int(key.split("|")[1])): v for key, v in run_fresh(code).items()}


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
                "against": "target 300 pairs/s",
                "ratio": one / 300.0,
            }
        )
        out.append(
            {
                "what": "mmflow prepare, 1 worker, IO included, no truth sidecar (as real mmBody)",
                "pairs_per_s": rates["raw_no_truth", 1],
                "against": "target 300 pairs/s",
                "ratio": rates["raw_no_truth", 1] / 300.0,
            }
        )
        out.append(
            {
                "what": "mmflow prepare, 2 workers",
                "pairs_per_s": rates["raw", 2],
                "against": "1 worker (scaling)",
                "ratio": rates["raw", 2] / one,
            }
        )
    return out


def bench_compile(repeats: int, n_points: int = 512, batch: int = 16) -> list[dict]:
    """Training with ``--compile`` (torch.compile of the decoder) against without."""
    plain = training_step(n_points, batch)
    try:
        compiled = training_step(n_points, batch, compile_decoder=True)
        t_c, t_p = median_times([compiled, plain], repeats, warmup=2)
    except Exception as exc:  # noqa: BLE001 - a compiler that fails here is a finding to report
        return [{"what": "training step with --compile", "note": f"torch.compile failed: {str(exc)[:120]}"}]
    return [
        {
            "what": f"DiFF training step with --compile (decoder compiled), N={n_points}, batch {batch}",
            "median_ms": t_c * 1000,
            "samples_per_s": batch / t_c,
            "against": "the same step without --compile",
            "against_ms": t_p * 1000,
            "ratio": t_c / t_p,
            "target": "measured; off by default",
        }
    ]


def peak_memory_unfused(n: int = 4096) -> list[dict]:
    """Peak resident memory of DiFF inference (paper model, N = n, batch 1) through the
    code path CUDA runs (unfused neighbour block, cdist kNN, no C++ kernel), in a fresh
    process on the CPU: RSS after the run minus RSS before it."""
    code = (
        "import json, resource, sys, torch\n"
        "import os; os.environ['MMFLOW_KERNELS'] = 'eager'\n"
        "from diff_model.config import CONFIGS; from diff_model.network import DiFF\n"
        "from diff_model.flow_matching import sample_flow; from diff_model.batch import PairBatch\n"
        "torch.manual_seed(0); m = DiFF(CONFIGS['paper'].model).eval()\n"
        f"p = torch.randn(1, {n}, 3) * 0.3 + torch.tensor([0.0, 3.5, 0.0]); f = torch.randn(1, {n}, 2)\n"
        "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        f"sample_flow(m, PairBatch(p, p + 0.01, f, f), torch.zeros(1, {n}, 3), 10)\n"
        "after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "json.dump({'peak_mib': (after - before) / 1024}, sys.stdout)"
    )
    try:
        peak = run_fresh(code)["peak_mib"]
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


def bench_gpu_inference(dev, repeats: int, n: int = 512, steps: int = 10) -> list[dict]:
    """DiFF (paper model) against our FLOT on one GPU, batch 1."""

    torch.manual_seed(0)
    diff, flot = DiFF(CONFIGS["paper"].model).to(dev).eval(), FLOT().to(dev).eval()
    p1 = torch.randn(1, n, 3, device=dev) * 0.3 + torch.tensor([0.0, 3.5, 0.0], device=dev)
    p2, f, s0 = p1 + 0.01 * torch.randn_like(p1), torch.randn(1, n, 2, device=dev), torch.zeros(1, n, 3, device=dev)
    with torch.no_grad():
        td, tf = median_times(
            [lambda: sample_flow(diff, PairBatch(p1, p2, f, f), s0, steps), lambda: flot(p1, p2)],
            repeats * 4,
            warmup=3,
            sync=torch.cuda.synchronize,
        )
    return [
        {
            "what": f"DiFF inference on {dev}, paper model, N={n}, {steps} Euler steps, batch 1",
            "median_ms": td * 1000,
            "against": f"FLOT baseline on the same GPU, N={n}",
            "against_ms": tf * 1000,
            "ratio": td / tf,
            "target": "paper (RTX 4080): 10.10 / 19.05 = 0.53",
        }
    ]


def bench_gpu_training(dev, repeats: int) -> list[dict]:
    """Training samples/s of the paper model (N = 512, batch 16) on one GPU: float32,
    bf16 autocast and the compiled decoder."""

    rows = []
    for amp, comp in (("off", False), ("bf16", False), ("off", True)):
        try:
            t = median_time(training_step(512, 16, str(dev), amp, comp), repeats, warmup=2)
        except Exception as exc:  # noqa: BLE001 - report what failed on this card
            rows.append({"what": f"training, amp {amp}, compile {comp}", "note": f"failed: {str(exc)[:120]}"})
            continue
        torch.cuda.synchronize()
        rows.append(
            {
                "what": f"DiFF training step on {dev}, paper model, N=512, batch 16, amp {amp}"
                + (", --compile" if comp else ""),
                "median_ms": t * 1000,
                "samples_per_s": 16 / t,
                "against": "",
                "ratio": None,
            }
        )
    return rows


def bench_gpu_memory(dev, n: int = 4096) -> list[dict]:
    """Peak GPU memory of DiFF inference (paper model, N = n, batch 1)."""

    model = DiFF(CONFIGS["paper"].model).to(dev).eval()
    p = torch.randn(1, n, 3, device=dev) * 0.3 + torch.tensor([0.0, 3.5, 0.0], device=dev)
    f = torch.randn(1, n, 2, device=dev)
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats(dev)
    base = torch.cuda.memory_allocated(dev)
    sample_flow(model, PairBatch(p, p + 0.01, f, f), torch.zeros(1, n, 3, device=dev), 10)
    torch.cuda.synchronize()
    peak = (torch.cuda.max_memory_allocated(dev) - base) / 2**20
    return [
        {
            "what": f"peak GPU memory of DiFF inference on {dev}, paper model, N={n}",
            "median_ms": None,
            "against": "",
            "ratio": None,
            "note": f"{peak:.0f} MiB above the model and inputs",
        }
    ]


def bench_ddp_smoke(device: str, workdir: Path) -> list[dict]:
    """A 2-process torchrun training of the tiny config on small synthetic shards (both
    processes share the one GPU when only one is present)."""

    synthesize(workdir / "raw", SynthConfig(train_sequences=2, test_sequences=1, frames=8, seed=3), progress=False)
    prepare(workdir / "raw", workdir / "shards", PrepareConfig(), progress=False)
    t = time.perf_counter()
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node",
            "2",
            "-m",
            "diff_model.cli",
            "train",
            "--shards",
            str(workdir / "shards"),
            "--config",
            "tiny",
            "--out",
            str(workdir / "ddp"),
            "--device",
            device,
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    seconds = time.perf_counter() - t
    if r.returncode != 0:
        return [{"what": "2-process DDP smoke run", "note": f"failed: {r.stderr.strip()[-200:]}"}]
    last = json.loads((workdir / "ddp" / "metrics.jsonl").read_text().splitlines()[-1])
    return [
        {
            "what": f"2-process DDP smoke run (torchrun, tiny config, {device})",
            "median_ms": seconds * 1000,
            "against": "",
            "ratio": None,
            "note": f"world size {last['world_size']}, weight spread across ranks {last['ranks_weight_spread']}",
        }
    ]


def run_gpu_suite(device: str, repeats: int) -> list[dict]:
    """Every GPU row (about 3 minutes on one card)."""

    dev = resolve_device(device)
    if dev.type != "cuda":
        raise click.UsageError(f"--device {device}: the GPU suite needs a CUDA device")
    torch.backends.cudnn.benchmark = True
    rows = bench_gpu_inference(dev, repeats) + bench_gpu_training(dev, repeats) + bench_gpu_memory(dev)
    with tempfile.TemporaryDirectory() as tmp:
        rows += bench_ddp_smoke(device, Path(tmp))
    return rows


def _fmt(v, spec=".2f"):
    return "–" if v is None else format(v, spec)


def write_table(rows: list[dict], info: dict, out_dir: Path, command: str, stem: str = "speed") -> Path:

    lines = [
        "# Speed benchmark",
        "",
        f"Command: `{command}`",
        "",
        f"Machine: {info['machine']}; {info['processor']}; device {info['device']}; torch {info['torch']}; "
        f"commit {info['git_commit']}. Medians of several runs after a warm-up, measured side by side in one "
        "run.",
        "",
        "| what | median (ms) | rate | against | against (ms) | ratio | target / note |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        rate = r.get("samples_per_s") or r.get("pairs_per_s") or r.get("frames_per_s")
        unit = next((f" {u}/s" for u in ("samples", "pairs", "frames") if f"{u}_per_s" in r), "")
        lines.append(
            f"| {r['what']} | {_fmt(r.get('median_ms'))} | {_fmt(rate, '.1f') + unit if rate else '–'} | "
            f"{r.get('against', '')} | {_fmt(r.get('against_ms'))} | {_fmt(r.get('ratio'))} | "
            f"{r.get('target', '') or r.get('note', '')} |"
        )
    md = atomic_write(out_dir / f"{stem}.md", "\n".join(lines) + "\n")
    write_json(out_dir / f"{stem}.json", {"machine": info, "command": command, "rows": rows})
    return md


@click.command(cls=GuardedCommand, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--out", type=click.Path(path_type=Path), default=Path("runs/speed"), show_default=True)
@click.option("--repeats", default=5, show_default=True)
@click.option(
    "--rows", "rational_rows", default=16 * 512 * 24, show_default=True, help="Rows of the rational benchmark."
)
@click.option("--sizes", default="128,512,1024,4096", show_default=True, help="Inference point counts.")
@click.option("--skip-data", is_flag=True, help="Skip the data-side rows.")
@click.option("--quick", is_flag=True, help="Small sizes (a smoke run, not a measurement).")
@click.option(
    "--device",
    default="cpu",
    show_default=True,
    help="cpu: every CPU row (speed.md); cuda or cuda:N: the GPU suite (speed_gpu.md): inference against "
    "FLOT, training samples/s (float32, bf16, --compile), peak memory at N=4096, a 2-process DDP run.",
)
def main(out, repeats, rational_rows, sizes, skip_data, quick, device):
    """Time the hot paths and write OUT/speed.md and speed.json (speed_gpu.* with --device cuda)."""

    command = "python -m pipelines.bench_speed " + " ".join(sys.argv[1:])
    if device != "cpu":
        md = write_table(run_gpu_suite(device, repeats), machine_info(), Path(out), command, stem="speed_gpu")
        click.echo(md.read_text())
        return
    if quick:
        repeats, rational_rows, sizes = 2, 4096, "64,128"
    rows = bench_rational(rational_rows, repeats)
    rows += bench_neighbour_block(repeats, *((2, 64, 8, 16) if quick else ()))
    with kernels("auto"):  # the default kernels, whatever the caller's environment says
        ns = [int(s) for s in sizes.split(",")]
        rows += bench_inference(ns, repeats)
        rows += bench_inference_fresh_process(512 if 512 in ns else ns[0], repeats)
        rows += bench_training(max(2, repeats // 2), *((64, 2) if quick else (512, 16)))
        rows += bench_temporal(max(2, repeats // 2), *((64, 2, "tiny") if quick else (512, 16, "paper")))
        if not quick:
            rows += bench_compile(max(2, repeats // 2))
    rows += peak_memory_unfused(512 if quick else 4096)
    rows += bench_knn(512 if quick else 4096, repeats)
    if not skip_data:
        rows += bench_data(1, 8, 2) if quick else bench_data(3)
    md = write_table(rows, machine_info(), Path(out), command)
    click.echo(md.read_text())


if __name__ == "__main__":
    main()
