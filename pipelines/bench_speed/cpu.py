"""The speed benchmark's CPU rows: the rational kernel, the neighbour block, inference against FLOT,
training steps, run batches, temporal DiFF, kNN, ``--compile``, peak memory and the data side."""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from diff_model.config import CONFIGS, TrainConfig
from diff_model.data.batch import PairBatch, collate_pairs
from diff_model.data.pairs import FixedSizePairs, open_split, pair_runs
from diff_model.flow_matching import StartSpec, masked_velocity_mse, rectified_path, start_state
from diff_model.model import kan
from diff_model.model.flot import FLOT
from diff_model.model.kernels import cpp_extension
from diff_model.model.neighbors import CHUNK, knn
from diff_model.model.network import DiFF, Encoded, sample_flow
from diff_model.predict.methods import build_model, model_loss, predictor_for
from diff_model.training.distributed import Distributed
from diff_model.training.loop import _autocast, epoch_batches
from diff_model.training.schedule import make_optimizer
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.synth import SynthConfig, synthesize
from pipelines.bench_speed.harness import (
    interleaved_times,
    kernels,
    median_time,
    median_times,
    ratio_fields,
    run_fresh,
    timed_ratio,
    under,
    unfused_neighbours,
)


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


#: The synthetic recordings the training rows draw their batches from: 2 train subjects of
#: 40 frames, enough for a run of 16 consecutive pairs under a 7-frame causal window.
BENCH_SUBJECTS, BENCH_FRAMES = 2, 40


@functools.cache
def bench_shards() -> Path:
    """A small synthetic shard folder (``BENCH_SUBJECTS`` x ``BENCH_FRAMES``), made once per
    process in a temporary folder that is removed when the process exits."""
    tmp = Path(tempfile.mkdtemp(prefix="mmflow-bench-"))
    atexit.register(shutil.rmtree, tmp, True)
    synth = SynthConfig(train_sequences=BENCH_SUBJECTS, test_scenes=(), frames=BENCH_FRAMES, seed=0)
    synthesize(tmp / "raw", synth, progress=False)
    prepare(tmp / "raw", tmp / "shards", PrepareConfig(), progress=False)
    return tmp / "shards"


def training_batch(cfg: TrainConfig, n_points: int, batch: int, device="cpu") -> PairBatch:
    """The first batch that training of ``cfg`` at N = ``n_points`` and this batch size
    would draw from ``bench_shards``, made by the training code itself (``FixedSizePairs``,
    the pair runs of ``run_batches``, ``epoch_batches``): real crops, windows and labels."""
    cfg = replace(cfg, batch_size=batch, n_points=n_points)
    split = open_split(bench_shards(), "train")
    runs = pair_runs(split.samples, batch // cfg.runs_per_batch) if cfg.run_batches else None
    data = FixedSizePairs(
        split, n_points, cfg.seed, None, cfg.augment, cfg.model.window_offsets, cfg.seg_weight > 0, runs
    )
    loader = torch.utils.data.DataLoader(data, **epoch_batches(data, cfg, 0, Distributed()))
    return next(iter(loader)).to(torch.device(device))


def training_step(
    n_points: int = 512, batch: int = 16, device: str = "cpu", amp: str = "off", compile_decoder: bool = False
):
    """One AdamW step of the paper model on a training batch (``training_batch``), as a closure."""

    cfg = CONFIGS["paper"]
    torch.manual_seed(0)
    dev = torch.device(device)
    model = DiFF(cfg.model).to(dev)
    if compile_decoder:
        model.decoder.compile()
    opt = make_optimizer(model, cfg)
    b = training_batch(cfg, n_points, batch, dev)
    gen = torch.Generator(device=dev).manual_seed(0)
    autocast = _autocast(dev, amp)

    def step():
        with autocast:
            loss = model_loss(model, b, cfg, gen)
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
    """One AdamW step of a named config (two-frame or temporal) on its training batch
    (``training_batch``), as a closure: the temporal one also encodes its context frames.
    ``runs``: the batch is one run of consecutive pairs (``TrainConfig.run_batches``), whose
    shared frames are encoded once; for a two-frame config, frame K + 1 of each pair is
    frame K of the next."""

    cfg = CONFIGS[config]
    if runs:
        cfg = replace(cfg, run_batches=True)
    torch.manual_seed(0)
    model = build_model(cfg)
    opt = make_optimizer(model, cfg)
    b = training_batch(cfg, n_points, batch)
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
    b = training_batch(cfg, n_points, batch)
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
        loss = model_loss(model, b, cfg, gen)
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


#: The online target of causal DiFF-T: the Arbe radar's frame rate, one prediction per
#: frame as the frames arrive (frames/s).
ONLINE_TARGET_FPS = 30


def bench_online(repeats: int, n_points: int = 512, base: str = "paper", frames: int = 24) -> list[dict]:
    """Causal DiFF-T predicting one sequence frame by frame, as it would online (each frame
    encoded once, its window's other frames from the predictor's memory), at its config's
    ODE steps and at 1 step, interleaved with the two-frame model at its own steps;
    frames/s against the radar's ``ONLINE_TARGET_FPS``."""
    causal = f"{base}-t-causal"
    samples = synthetic_window_samples(frames, n_points, CONFIGS[causal].model.window_offsets)
    torch.manual_seed(0)
    models = {c: build_model(CONFIGS[c]).eval() for c in (base, causal)}

    def sequence(config: str, steps: int | None):  # a new predictor each pass: nothing stays encoded
        predictor = predictor_for(models[config], CONFIGS[config], "doppler", steps)
        return [predictor.predict(s) for s in samples]

    runs = [(base, None), (causal, None), (causal, 1)]
    times = interleaved_times([lambda c=c, k=k: sequence(c, k) for c, k in runs], max(2, repeats // 2), warmup=1)
    rows = []
    for (config, steps), t in zip(runs[1:], times[1:]):
        timed = ratio_fields(t, times[0])
        per_frame_ms = timed["median_ms"] / len(samples)
        rows.append(
            {
                "what": f"online prediction, {config}, {steps or CONFIGS[config].steps} ODE steps, N={n_points}, "
                f"{len(samples)} frames of one sequence in order",
                **timed,
                "median_ms": per_frame_ms,
                "against_ms": timed["against_ms"] / len(samples),
                "frames_per_s": 1000 / per_frame_ms,
                "against": f"{base} two-frame model, {CONFIGS[base].steps} steps",
                "target": f">= {ONLINE_TARGET_FPS} frames/s",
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
