"""The speed benchmark's GPU suite (``--device cuda``): inference against FLOT, training samples/s
(float32, bf16, ``--compile``), peak memory at N = 4096 and a 2-process DDP run."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import click
import torch

from diff_model.config import CONFIGS
from diff_model.data.batch import PairBatch
from diff_model.model.flot import FLOT
from diff_model.model.network import DiFF, sample_flow
from diff_model.training.distributed import resolve_device
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.synth import SynthConfig, synthesize
from pipelines.bench_speed.harness import median_time, timed_ratio
from pipelines.bench_speed.training import training_step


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
