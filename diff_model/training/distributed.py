"""Devices and data parallel training under torchrun: one process per GPU, any number of nodes;
gloo on the CPU."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from diff_model.training.checkpoint import TrainingError


def resolve_device(name: str | None = "auto") -> torch.device:
    """'auto' (CUDA when available, else CPU), 'cpu', 'cuda', 'cuda:N' or 'mps';
    TrainingError with one line when the device is not there."""
    name = (name or "auto").strip()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise TrainingError(f"--device {name!r}: expected auto, cpu, cuda, cuda:N or mps") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise TrainingError(
                f"--device {name}: CUDA is not available here (torch {torch.__version__}); use --device cpu"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise TrainingError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) here")
    elif dev.type == "mps" and not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
        raise TrainingError(f"--device {name}: Apple MPS is not available here; use --device cpu")
    elif dev.type not in ("cpu", "cuda", "mps"):
        raise TrainingError(f"--device {name!r}: expected auto, cpu, cuda, cuda:N or mps")
    return dev


def rank_device(device: str | None, local_rank: int | None) -> torch.device:
    """The device of this process: under torchrun on CUDA, GPU ``LOCAL_RANK`` (made the
    current device, as torch's DDP notes require, before any model is built). With more
    processes on a node than GPUs (a smoke test on one GPU), ranks share GPUs round-robin."""
    dev = resolve_device(device)
    if dev.type == "cuda" and local_rank is not None:
        dev = torch.device("cuda", local_rank % torch.cuda.device_count())
        torch.cuda.set_device(dev)
    return dev


def process_group_backend(dev: torch.device) -> str:
    """nccl on CUDA with one GPU per process; gloo on the CPU, and where processes of a
    node share a GPU (nccl refuses two ranks on one device)."""
    if dev.type != "cuda":
        return "gloo"
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
    return "nccl" if local_world <= torch.cuda.device_count() else "gloo"


@dataclass(frozen=True)
class Distributed:
    """This process's place in the job: rank, world size and local rank (None alone)."""

    rank: int = 0
    world: int = 1
    local_rank: int | None = None


def start_distributed(device: str | None) -> tuple[Distributed, torch.device]:
    """Join the torchrun job when WORLD_SIZE > 1: the device first (GPU LOCAL_RANK on
    CUDA), then the process group (nccl on CUDA, gloo on the CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Distributed(), resolve_device(device)
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = rank_device(device, local)
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group(process_group_backend(dev))
    return Distributed(torch.distributed.get_rank(), world, local), dev


def barrier(dev: torch.device) -> None:
    """A barrier that names this process's GPU for nccl."""
    if dev.type == "cuda" and torch.distributed.get_backend() == "nccl":
        torch.distributed.barrier(device_ids=[dev.index])
    else:
        torch.distributed.barrier()


def ranks_weight_spread(model: torch.nn.Module) -> float:
    """Max over parameters of (max over ranks - min over ranks): 0.0 when every rank
    holds the same weights, as data parallel training must."""
    vec = torch.cat([p.detach().reshape(-1).double() for p in model.parameters()])
    hi, lo = vec.clone(), vec.clone()
    torch.distributed.all_reduce(hi, op=torch.distributed.ReduceOp.MAX)
    torch.distributed.all_reduce(lo, op=torch.distributed.ReduceOp.MIN)
    return float((hi - lo).abs().max())


def ranks_failed(finite: bool, dist: "Distributed", dev: torch.device) -> list[int]:
    """The ranks whose loss was not finite at this step (every rank learns it at once, so
    that none waits for a peer that stopped: one small all-gather per step)."""
    if dist.world == 1:
        return [] if finite else [0]
    flag = torch.tensor([1.0 if finite else 0.0], device=dev)
    flags = [torch.zeros_like(flag) for _ in range(dist.world)]
    torch.distributed.all_gather(flags, flag)
    return [r for r, f in enumerate(flags) if f.item() == 0.0]
