"""Devices and data parallel training under torchrun: one process per GPU, any number of nodes;
gloo on the CPU."""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta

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


#: Environment variable that names the process group's backend (nccl or gloo) where the
#: rule of ``process_group_backend`` guesses wrong.
BACKEND_ENV = "MMFLOW_DDP_BACKEND"
#: How long a rank waits in a collective before the job is declared hung (minutes; the
#: environment variable overrides it). Ranks 1..N wait while rank 0 validates and saves a
#: checkpoint after every epoch, which on a paper run can outlast torch's 10-minute default.
PROCESS_GROUP_TIMEOUT_MIN = 60
TIMEOUT_ENV = "MMFLOW_DDP_TIMEOUT_MIN"


def process_group_backend(dev: torch.device) -> str:
    """nccl on CUDA with a GPU per process; gloo on the CPU, and where processes of a
    node share a GPU (nccl refuses two ranks on one device). A process has a GPU of its
    own when the node shows at least as many GPUs as it runs processes, or when it sees
    exactly one GPU through CUDA_VISIBLE_DEVICES (a launcher that binds one GPU to each
    task). ``MMFLOW_DDP_BACKEND`` overrides the rule."""
    forced = os.environ.get(BACKEND_ENV, "").strip()
    if forced:
        if forced not in ("nccl", "gloo"):
            raise TrainingError(f"{BACKEND_ENV}={forced!r}: expected nccl or gloo")
        return forced
    if dev.type != "cuda":
        return "gloo"
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
    bound = torch.cuda.device_count() == 1 and len(os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",")) == 1
    return "nccl" if local_world <= torch.cuda.device_count() or bound else "gloo"


def process_group_timeout() -> timedelta:
    """``PROCESS_GROUP_TIMEOUT_MIN``, or ``MMFLOW_DDP_TIMEOUT_MIN`` where it is set."""
    raw = os.environ.get(TIMEOUT_ENV, "").strip()
    try:
        minutes = float(raw) if raw else PROCESS_GROUP_TIMEOUT_MIN
    except ValueError:
        minutes = -1.0
    if not 0 < minutes < float("inf"):
        raise TrainingError(f"{TIMEOUT_ENV}={raw!r}: expected a positive number of minutes")
    return timedelta(minutes=minutes)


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
        dev = resolve_device(device)
        if dev.type == "cuda":  # the current device, so pinned memory and synchronize() use this GPU
            dev = torch.device("cuda", torch.cuda.current_device() if dev.index is None else dev.index)
            torch.cuda.set_device(dev)
        return Distributed(), dev
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = rank_device(device, local)
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group(process_group_backend(dev), timeout=process_group_timeout())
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


def ranks_values(values: list[int], dist: "Distributed", dev: torch.device) -> list[list[int]]:
    """Every rank's ``values`` (e.g. the epoch and step a resume restored), by rank; every
    rank learns them all."""
    if dist.world == 1:
        return [list(values)]
    mine = torch.tensor(values, dtype=torch.int64, device=dev)
    every = [torch.zeros_like(mine) for _ in range(dist.world)]
    torch.distributed.all_gather(every, mine)
    return [t.tolist() for t in every]


def ranks_failed(finite: bool, dist: "Distributed", dev: torch.device) -> list[int]:
    """The ranks whose loss was not finite at this step (every rank learns it at once, so
    that none waits for a peer that stopped: one small all-gather per step)."""
    if dist.world == 1:
        return [] if finite else [0]
    flag = torch.tensor([1.0 if finite else 0.0], device=dev)
    flags = [torch.zeros_like(flag) for _ in range(dist.world)]
    torch.distributed.all_gather(flags, flag)
    return [r for r, f in enumerate(flags) if f.item() == 0.0]
