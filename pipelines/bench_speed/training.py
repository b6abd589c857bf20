"""The speed benchmark's training rows: a training step of DiFF and FLOT, run batches of
temporal DiFF, the step's parts profiled, and ``--compile``."""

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
from diff_model.model.network import DiFF, Encoded
from diff_model.predict.methods import build_model, model_loss
from diff_model.training.distributed import Distributed
from diff_model.training.loop import _autocast, epoch_batches
from diff_model.training.schedule import make_optimizer
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.synth import SynthConfig, synthesize
from pipelines.bench_speed.harness import (
    interleaved_times,
    median_times,
    ratio_fields,
    timed_ratio,
    under,
    unfused_neighbours,
)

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
