"""Speed benchmark: every hot path timed side by side with what it is compared against.

    python -m pipelines.bench_speed --out pipelines/results

Each row: what was timed, the median of several runs after a warm-up, the comparison and
the ratio. Timings belong here, never in the test suite.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import click
import numpy as np
import torch

from diff_model.config import CONFIGS
from diff_model.data.batch import PairBatch, collate_pairs
from diff_model.data.pairs import FixedSizePairs, context_offsets
from diff_model.flow_matching import StartSpec, flow_matching_loss, masked_velocity_mse, rectified_path, start_state
from diff_model.model import kan, neighbors
from diff_model.model.flot import FLOT
from diff_model.model.kernels import cpp_extension
from diff_model.model.neighbors import CHUNK, knn
from diff_model.model.network import DiFF, Encoded, sample_flow
from diff_model.predict.methods import build_model, model_loss, predictor_for
from diff_model.training.loop import _autocast, make_optimizer, resolve_device
from mmflow_data.errors import GuardedCommand
from mmflow_data.files import atomic_write
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.synth import SynthConfig, synthesize

from .bench_viewer import bench_viewer
from .report_blocks import machine_info, write_json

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


def under(context, fn):
    """``fn`` run inside a fresh ``context()`` at every call (a kernel choice, the unfused
    neighbour block), so that two set-ups can be interleaved repeat by repeat."""

    def run():
        with context():
            return fn()

    return run


def run_fresh(code: str, allocator_pinned: bool = True):
    """Run ``code`` in a new Python process at the repository root and return the JSON it
    prints; RuntimeError with the end of its stderr when it fails. ``allocator_pinned``
    False: without ``pin_process``'s glibc pins, as a command the user starts runs."""

    env = dict(os.environ)
    if not allocator_pinned:
        for name in MALLOC_PINS:
            env.pop(name, None)
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1], env=env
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
    timed = timed_ratio(step, under(unfused_neighbours, step), repeats, warmup=1)
    return [
        {
            "what": f"DiFF training step, paper model, N={n_points}, batch {batch}",
            **timed,
            "samples_per_s": batch / timed["median_ms"] * 1000,
            "against": f"same step, neighbour block unfused and kNN by cdist "
            f"({batch / timed['against_ms'] * 1000:.1f} samples/s)",
            "target": "report, then raise",
        }
    ]


def temporal_training_step(config: str, n_points: int, batch: int, runs: bool = False):
    """One AdamW step of a named config (two-frame or temporal) on a random batch of
    windows, as a closure: the temporal one also encodes its context frames. ``runs``: the
    batch is one run of consecutive pairs (``TrainConfig.run_batches``), whose shared
    frames carry one key, so that each is encoded once; for a two-frame config, frame K + 1
    of each pair is frame K of the next."""

    cfg = CONFIGS[config]
    if runs:
        cfg = replace(cfg, run_batches=True)
    torch.manual_seed(0)
    model, W = build_model(cfg), len(context_offsets(cfg.model.window_offsets))
    opt = make_optimizer(model, cfg)
    b = random_pair_batch(batch, n_points)
    if not W and runs:  # pair b is frames b and b + 1 of one table
        table = b["pc1"][:1] + 0.01 * torch.randn(batch + 1, n_points, 3).cumsum(0)
        feats = torch.randn(batch + 1, n_points, 2)
        b.update(pc1=table[:-1], pc2=table[1:], feat1=feats[:-1], feat2=feats[1:], pair_key=torch.arange(batch))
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
        table = torch.cat([key.reshape(-1), torch.arange(batch)]).unique()
        pcs = b["pc1"][:1] + 0.01 * torch.randn(len(table), n_points, 3)
        feats = torch.randn(len(table), n_points, 2)
        row, own = torch.searchsorted(table, key), torch.searchsorted(table, torch.arange(batch))
        b.update(win_pc=pcs[row], win_feat=feats[row], win_key=key)
        b.update(pc1=pcs[own], feat1=feats[own], pair_key=torch.arange(batch))  # pair b's frame K is frame b
    b = PairBatch(**b)
    gen = torch.Generator().manual_seed(0)

    def step():
        loss = model_loss(model, b, cfg, gen)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def bench_run_batches(repeats: int, configs=(("cpu", 256, 8), ("paper", 512, 16))) -> list[dict]:
    """Two-frame DiFF's training step with run batches (each frame of a run encoded once,
    on the run's centre) against its step on shuffled pairs, per config, interleaved."""
    rows = []
    for config, n_points, batch in configs:
        shuffled, run = interleaved_times(
            [temporal_training_step(config, n_points, batch, runs=r) for r in (False, True)], repeats, warmup=1
        )
        timed = ratio_fields(run, shuffled)
        rows.append(
            {
                "what": f"training step, {config}, run batches, N={n_points}, batch {batch}",
                **timed,
                "samples_per_s": batch / timed["median_ms"] * 1000,
                "against": f"{config} step on shuffled pairs ({batch / timed['against_ms'] * 1000:.1f} samples/s)",
                "target": "report (off for two-frame DiFF: its EPE cost, speed_notes.md)",
            }
        )
    return rows


def training_step_parts(config: str, n_points: int, batch: int) -> dict:
    """Closures of one DiFF training step of a named config on a random batch and of each of
    its parts, forward and backward: the shared encoder on both clouds, the cost volume
    (from detached encodings), the decoder and loss (from a detached condition), the
    AdamW step, and the assembly of a batch (``FixedSizePairs`` items of 300-point shard
    samples, collated)."""
    cfg = CONFIGS[config]
    torch.manual_seed(0)
    model = DiFF(cfg.model)
    opt = make_optimizer(model, cfg)
    b = PairBatch(**random_pair_batch(batch, n_points))
    spec, gen = StartSpec.of(cfg), torch.Generator().manual_seed(0)
    enc = model.encode_pair(b)
    f1, f2 = enc.f1.detach().requires_grad_(), enc.f2.detach().requires_grad_()
    detached = Encoded(b.pc1, b.pc2, f1, f2)
    s0 = start_state(spec, b.prior_doppler, b.prior_radial, gen, xyz=b.pc1)
    t = torch.rand(batch, generator=gen)
    path = rectified_path(s0, b.flow, t)
    c = model.condition(detached, path.s_t).detach().requires_grad_()
    samples = synthetic_window_samples(batch + 1, 300, (1,))
    pairs = FixedSizePairs(samples, n_points, seed=0)

    def full():
        loss = flow_matching_loss(model, b, spec, cfg.model.conditioning == "dynamic", gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def encoder():
        e = model.encode_pair(b)
        (e.f1.sum() + e.f2.sum()).backward()

    return {
        "whole step": full,
        "encoder, both clouds": encoder,
        "cost volume": lambda: model.condition(detached, path.s_t).sum().backward(),
        "decoder and loss": lambda: masked_velocity_mse(
            model.velocity(c, path.s_t, t), path.target, b.flow_valid
        ).backward(),
        "AdamW step": opt.step,
        "batch assembly (data)": lambda: collate_pairs([pairs[i] for i in range(batch)]),
    }


def profile_training(repeats: int, configs=(("cpu", 256, 8), ("paper", 512, 16))) -> list[dict]:
    """Where a training step's time goes: each part of ``training_step_parts`` (forward and
    backward) interleaved with the whole step, as a share of it. The parts are timed
    apart, so their sum differs from the whole by what joins them (the start state, the
    path, autograd's bookkeeping), given as 'rest'."""
    rows = []
    for config, n_points, batch in configs:
        parts = training_step_parts(config, n_points, batch)
        times = dict(zip(parts, median_times(list(parts.values()), repeats, warmup=2)))
        whole = times.pop("whole step")
        data = times.pop("batch assembly (data)")
        times["rest"] = max(0.0, whole - sum(times.values()))
        for part, t in times.items():
            rows.append({"config": config, "part": part, "median_ms": t * 1000, "share_of_step": t / whole})
        rows.append({"config": config, "part": "whole step", "median_ms": whole * 1000, "share_of_step": 1.0})
        rows.append(
            {"config": config, "part": "batch assembly (data)", "median_ms": data * 1000, "share_of_step": data / whole}
        )
    return rows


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
    times = interleaved_times(closures, repeats, warmup=1)
    labels = [f"{name}, random pairs" for name in names[1:]] + [f"{name}, run batches" for name in names[1:]]
    for label, t in zip(labels, times[1:]):
        timed = ratio_fields(t, times[0])
        rows.append(
            {
                "what": f"training step, {label}, N={n_points}, batch {batch}",
                **timed,
                "samples_per_s": batch / timed["median_ms"] * 1000,
                "against": f"{base} two-frame step",
                "target": "<= 1.5",
            }
        )
    for name in names[1:]:
        models = [(build_model(CONFIGS[c]).eval(), CONFIGS[c]) for c in (base, name)]
        samples = synthetic_window_samples(24, n_points, CONFIGS[name].model.window_offsets)

        def sequence(model, cfg):  # a new predictor each pass: no frame stays encoded from the last one
            predictor = predictor_for(model, cfg, "doppler")
            return [predictor.predict(s) for s in samples]

        t_two, t_t = interleaved_times(
            [lambda m=m, c=c: sequence(m, c) for m, c in models], max(2, repeats // 2), warmup=1
        )
        timed = ratio_fields(t_t, t_two)
        rows.append(
            {
                "what": f"inference per pair, {name}, N={n_points}, {len(samples)} consecutive pairs",
                **timed,
                "median_ms": timed["median_ms"] / len(samples),
                "against_ms": timed["against_ms"] / len(samples),
                "against": f"{base} two-frame model",
                "target": "<= 1.5",
            }
        )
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
    code = (
        "import json, sys; from pipelines.bench_speed import prepare_rates\n"
        f"r = prepare_rates({str(tmp)!r}, {repeats})\n"
        "json.dump({f'{raw}|{w}': v for (raw, w), v in r.items()}, sys.stdout)"
    )
    rates = run_fresh(code, allocator_pinned=False)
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


#: Interleaved repeats of the --compile row: its ratio is near 1, so its spread must be
#: narrow enough to say on which side of 1 it lies.
COMPILE_REPEATS = 12


def bench_compile(repeats: int = COMPILE_REPEATS, n_points: int = 512, batch: int = 16) -> list[dict]:
    """Training with ``--compile`` (torch.compile of the decoder) against without; the
    compilation happens in the warm-up."""
    plain = training_step(n_points, batch)
    try:
        compiled = training_step(n_points, batch, compile_decoder=True)
        timed = timed_ratio(compiled, plain, repeats, warmup=3)
    except Exception as exc:  # noqa: BLE001 - a compiler that fails here is a finding to report
        return [{"what": "training step with --compile", "note": f"torch.compile failed: {str(exc)[:120]}"}]
    spread = timed["ratio_spread"]
    verdict = "pays" if spread[1] < 1 else ("costs" if spread[0] > 1 else "no different")
    return [
        {
            "what": f"DiFF training step with --compile (decoder compiled), N={n_points}, batch {batch}",
            **timed,
            "samples_per_s": batch / timed["median_ms"] * 1000,
            "against": "the same step without --compile",
            "target": f"off by default; {verdict} over {repeats} interleaved steps",
        }
    ]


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


#: Points of the small warm-up inference before a memory measurement: its temporaries are
#: far smaller than the measured run's, so they cannot hide its peak.
WARM_UP_POINTS = 64


def peak_memory_unfused(n: int = 4096) -> list[dict]:
    """Peak resident memory of DiFF inference (paper model, N = n, batch 1) through the
    code path CUDA runs (unfused neighbour block, cdist kNN, no C++ kernel), in a fresh
    process on the CPU (``peak_rss_mib``), after a warm-up run on ``WARM_UP_POINTS``
    points that sets up the libraries' one-time buffers and thread pools."""
    code = (
        "import json, os, sys, torch\n"
        "os.environ['MMFLOW_KERNELS'] = 'eager'\n"
        "from diff_model.config import CONFIGS; from diff_model.model.network import DiFF\n"
        "from diff_model.model.network import sample_flow; from diff_model.data.batch import PairBatch\n"
        "from pipelines.bench_speed import peak_rss_mib\n"
        "torch.manual_seed(0); m = DiFF(CONFIGS['paper'].model).eval()\n"
        "def run(n):\n"
        "    p = torch.randn(1, n, 3) * 0.3 + torch.tensor([0.0, 3.5, 0.0]); f = torch.randn(1, n, 2)\n"
        "    sample_flow(m, PairBatch(p, p + 0.01, f, f), torch.zeros(1, n, 3), 10)\n"
        f"run({WARM_UP_POINTS})\n"
        f"json.dump({{'peak_mib': peak_rss_mib(lambda: run({n}))}}, sys.stdout)"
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
    pair = PairBatch(p1, p2, f, f)
    with torch.no_grad():
        timed = timed_ratio(
            lambda: sample_flow(diff, pair, s0, steps),
            lambda: flot(p1, p2),
            repeats * 4,
            warmup=3,
            sync=torch.cuda.synchronize,
        )
    return [
        {
            "what": f"DiFF inference on {dev}, paper model, N={n}, {steps} Euler steps, batch 1",
            **timed,
            "against": f"FLOT baseline on the same GPU, N={n}",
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


def ratio_text(r: dict) -> str:
    """A row's ratio with its interquartile range over interleaved repeats, where it has one."""
    if r.get("ratio") is None:
        return "–"
    spread = r.get("ratio_spread")
    return f"{r['ratio']:.2f}" + (f" [{spread[0]:.2f}, {spread[1]:.2f}]" if spread else "")


def write_table(
    rows: list[dict], info: dict, out_dir: Path, command: str, stem: str = "speed", profile: list[dict] = ()
) -> Path:
    """OUT/STEM.md and STEM.json of the timed rows, and of the training-step profile."""
    lines = [
        "# Speed benchmark",
        "",
        f"Command: `{command}`",
        "",
        f"Machine: {info['machine']}; {info['processor']}; device {info['device']}; torch {info['torch']}; "
        f"commit {info['git_commit']}; {info.get('pinned', 'settings not pinned')}. Medians of several runs after "
        "a warm-up; the two sides of every ratio run in turn, repeat by repeat, and the ratio is the median of "
        "the per-repeat ratios with their interquartile range in brackets.",
        "",
        "| what | median (ms) | rate | against | against (ms) | ratio [IQR] | target / note |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        rate = r.get("samples_per_s") or r.get("pairs_per_s") or r.get("frames_per_s")
        unit = next((f" {u}/s" for u in ("samples", "pairs", "frames") if f"{u}_per_s" in r), "")
        lines.append(
            f"| {r['what']} | {_fmt(r.get('median_ms'))} | {_fmt(rate, '.1f') + unit if rate else '–'} | "
            f"{r.get('against', '')} | {_fmt(r.get('against_ms'))} | {ratio_text(r)} | "
            f"{r.get('target', '') or r.get('note', '')} |"
        )
    if profile:
        lines += [
            "",
            "## Where a training step's time goes",
            "",
            "Each part forward and backward, timed apart and interleaved with the whole step (random batches; "
            "'rest' is the whole step less its timed parts; the batch assembly runs before a step, outside it).",
            "",
            "| config | part | median (ms) | share of the step |",
            "|---|---|---|---|",
        ]
        lines += [
            f"| {p['config']} | {p['part']} | {p['median_ms']:.1f} | {100 * p['share_of_step']:.0f} % |"
            for p in profile
        ]
    md = atomic_write(out_dir / f"{stem}.md", "\n".join(lines) + "\n")
    write_json(out_dir / f"{stem}.json", {"machine": info, "command": command, "rows": rows, "profile": list(profile)})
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
    pinned = pin_process()
    info = machine_info() | {
        "pinned": f"{pinned['threads']} threads, "
        + (
            f"glibc mmap threshold {pinned['mmap_threshold_bytes']} bytes and trim threshold "
            f"{pinned['trim_threshold_bytes']} bytes (the prepare rows keep glibc's own policy, as the CLI does)"
            if pinned["mmap_threshold_bytes"]
            else "allocator not pinned (not glibc)"
        )
    }
    if device != "cpu":
        md = write_table(run_gpu_suite(device, repeats), info, Path(out), command, stem="speed_gpu")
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
        rows += bench_run_batches(
            max(2, repeats // 2), (("tiny", 64, 2),) if quick else (("cpu", 256, 8), ("paper", 512, 16))
        )
        rows += bench_temporal(max(2, repeats // 2), *((64, 2, "tiny") if quick else (512, 16, "paper")))
        if not quick:
            rows += bench_compile()
    rows += peak_memory_unfused(512 if quick else 4096)
    rows += bench_knn(512 if quick else 4096, repeats)
    if not skip_data:
        rows += bench_data(1, 8, 2) if quick else bench_data(3)
        rows += bench_viewer(2 if quick else 5, 8 if quick else 60)
    with kernels("auto"):
        profile = profile_training(repeats, (("tiny", 64, 2),) if quick else (("cpu", 256, 8), ("paper", 512, 16)))
    md = write_table(rows, info, Path(out), command, profile=profile)
    click.echo(md.read_text())


if __name__ == "__main__":
    main()
