"""Training: AdamW with a cosine schedule over samples seen, exact resume from epoch
checkpoints (also extendable to more epochs), a JSON-lines metrics log, mixed precision
on CUDA, and data parallel training under torchrun (one process per GPU, any number of
nodes; gloo on the CPU).

Checkpoints hold only tensors and plain Python values (no pickled objects) and are read
with ``torch.load(weights_only=True)`` onto the CPU, then moved to the device.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import random
import resource
import time
from collections import Counter
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from diff_model.config import AMP_CHOICES, RunOptions, TrainConfig, from_dict
from diff_model.data.batch import collate_pairs
from diff_model.data.pairs import (
    IN_MEMORY_LIMIT_BYTES,
    FixedSizePairs,
    RunBatches,
    open_split,
    pair_runs,
    require_prior,
    split_bytes,
)
from diff_model.evaluation.evaluate import evaluate
from diff_model.evaluation.intervals import VAL_PER_PAIR, flattened
from diff_model.predict.baselines import DopplerPrior
from diff_model.predict.methods import METHODS, build_model, model_loss, predictor_for
from mmflow_data.errors import UserError
from mmflow_data.files import OutputFolder, append_line, atomic_write, check_log_file, remove_output
from mmflow_data.shards import load_index

CHECKPOINT = "checkpoint.pt"
METRICS_LOG = "metrics.jsonl"
#: Format of the checkpoint dict; older checkpoints (pickled RNG state) are refused.
CHECKPOINT_FORMAT = 2
#: Config fields that only set the run's length or logging: they may change on resume.
#: The first bytes of a checkpoint: torch.save writes a zip archive (or, in its legacy
#: format, a pickle stream starting with protocol opcode 0x80).
CHECKPOINT_MAGIC = (b"PK\x03\x04", b"\x80")
#: A learning rate above this (Adam) makes a diverging loss more likely than bad data.
SUSPECT_LR = 0.1
RESUMABLE_FIELDS = (
    "epochs",
    "log_every",
    "num_workers",
    "val_split",
    "val_max_samples",
    "stop_when_flat",
    "flat_window",
)
#: Per-epoch seeds of the data order and of the start-state noise: the config seed
#: times a large prime plus the epoch (times another prime) keeps every (seed, epoch,
#: rank) stream distinct; the primes are arbitrary but fixed, so runs reproduce.
ORDER_SEED_PRIME, NOISE_SEED_PRIME, EPOCH_SEED_PRIME = 100003, 7919, 104729


class TrainingError(UserError):
    """Training cannot start or continue; the message says why and where."""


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


# ----------------------------------------------------------------------------- checkpoints
def rng_state(device: torch.device) -> dict:
    """Every RNG state as tensors and plain values (loadable with weights_only=True)."""
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    version, py_state, py_gauss = random.getstate()
    out = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "name": name,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "gauss": float(gauss),
        },
        "python": {"version": version, "state": list(py_state), "gauss": py_gauss},
    }
    if device.type == "cuda":
        out["cuda"] = torch.cuda.get_rng_state(device)
    return out


def set_rng_state(state: dict, device: torch.device) -> None:
    """Restore ``rng_state``: the CPU generator from a CPU ByteTensor, the CUDA one only
    where CUDA is in use."""
    torch.set_rng_state(state["torch"].cpu())
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss"]))
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"].cpu(), device)


def load_checkpoint(path: Path) -> dict:
    """A checkpoint read safely onto the CPU (``weights_only=True``: tensors and plain
    values only, nothing executed); TrainingError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise TrainingError(f"{path}: checkpoint not found")
    with open(path, "rb") as f:
        head = f.read(4)
    if not head.startswith(CHECKPOINT_MAGIC):
        raise TrainingError(
            f"{path}: not a checkpoint (a diff-model checkpoint is a torch zip archive; this file starts with {head!r})"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if "weights_only" in str(exc) or "Unpickl" in type(exc).__name__ or "GLOBAL" in str(exc):
            raise TrainingError(
                f"{path}: refused: the file needs more than tensors and plain values to load "
                "(made by an older version of diff-model, or not by diff-model); "
                "nothing in it was run"
            ) from None
        raise TrainingError(f"{path}: not a readable checkpoint ({first})") from None
    if not isinstance(state, dict) or "model" not in state or "config" not in state:
        raise TrainingError(f"{path}: not a diff-model checkpoint (no model weights or config in it)")
    if state.get("format") != CHECKPOINT_FORMAT:
        raise TrainingError(
            f"{path}: checkpoint format {state.get('format')} was made by an older version of "
            f"diff-model (this one reads format {CHECKPOINT_FORMAT}); retrain it"
        )
    _check_weights(path, state["model"])
    return state


def _check_weights(path: Path, weights) -> None:
    """Weights that are a name-to-tensor mapping, every floating one finite: a model of
    NaN weights would score "nan" and exit 0."""
    if not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values()):
        raise TrainingError(f"{path}: the checkpoint's 'model' is not a mapping of names to weight tensors")
    bad = [k for k, v in weights.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise TrainingError(
            f"{path}: {len(bad)} weight tensors hold NaN or inf (first: '{bad[0]}'); the run diverged or the file "
            "was altered: retrain, or resume from an earlier checkpoint"
        )


def save_checkpoint(path: Path, st: "TrainState", cfg: TrainConfig, device: torch.device) -> None:
    state = {
        "format": CHECKPOINT_FORMAT,
        "model": st.model.state_dict(),
        "optimizer": st.opt.state_dict(),
        "epoch": st.epoch,
        "step": st.step,
        "samples_seen": st.samples_seen,
        "config": cfg.to_dict(),
        "rng": rng_state(device),
        "last": st.last,
        "train_data": st.data_id,
    }
    atomic_write(path, lambda tmp: torch.save(state, tmp))


def train_data_id(split) -> str:
    """A digest of a training split's pairs (sequence, K, points), so that a resume on
    other shards is refused while a moved shard folder still resumes."""

    rows = [[s["sequence"], int(s["k"]), int(s["points"])] for s in split.samples]
    return hashlib.sha256(json.dumps(rows).encode()).hexdigest()[:16]


def model_from_checkpoint(
    path: Path, cfg: TrainConfig | None = None, device="cpu"
) -> tuple[torch.nn.Module, TrainConfig]:
    """Rebuild the model of a checkpoint; a config that does not fit it is a clear error."""
    state = load_checkpoint(path)
    try:
        ck_cfg = from_dict(state["config"])
    except (ValueError, TypeError) as exc:
        raise TrainingError(f"{path}: the checkpoint's config is not valid ({exc})") from None
    cfg = cfg or ck_cfg
    model = build_model(cfg)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as exc:
        first = str(exc).splitlines()[0]
        raise TrainingError(
            f"{path}: checkpoint does not fit the config ({first}); it was trained with model={asdict(ck_cfg.model)}"
        ) from None
    return model.to(device).eval(), cfg


def resume_conflict(saved: TrainConfig, cfg: TrainConfig) -> str | None:
    """The first config field that differs and may not change on resume, or None."""
    for f in fields(TrainConfig):
        if f.name in RESUMABLE_FIELDS:
            continue
        a, b = getattr(saved, f.name), getattr(cfg, f.name)
        if a != b:
            if f.name == "model":
                diff = [g.name for g in fields(a) if getattr(a, g.name) != getattr(b, g.name)]
                return f"model.{diff[0]} ({getattr(a, diff[0])!r} in the checkpoint, {getattr(b, diff[0])!r} now)"
            return f"{f.name} ({a!r} in the checkpoint, {b!r} now)"
    return None


# ----------------------------------------------------------------------------- schedule
def cosine_lr(base_lr: float, samples_seen: int, total_samples: int) -> float:
    """The learning rate after ``samples_seen`` of ``total_samples``:
    base_lr * (1 + cos(pi * min(seen, total) / total)) / 2.

    It depends on samples, not steps, so a resume with another world size keeps its
    place. Extending a run (more epochs on resume) recomputes it over the new total from
    the samples already seen, as if the run had been planned that long from the start:
    the rate rises at the extension, then decays to zero at the new end."""
    frac = min(samples_seen, total_samples) / max(total_samples, 1)
    return base_lr * 0.5 * (1.0 + math.cos(math.pi * frac))


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    """AdamW, as the fused single-kernel implementation where this torch has it for the
    parameters' device (one pass per step instead of a handful of ops per parameter)."""
    try:
        return torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)


# ----------------------------------------------------------------------------- distributed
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


# ----------------------------------------------------------------------------- the loop
@dataclass
class TrainState:
    """What an epoch changes and a checkpoint keeps."""

    model: torch.nn.Module
    opt: torch.optim.Optimizer
    epoch: int = 0
    step: int = 0
    samples_seen: int = 0
    last: dict | None = None
    data_id: str = ""  # the training pairs' identity (``train_data_id``): a resume must use the same


def batch_names(data: FixedSizePairs, index: torch.Tensor) -> str:
    """'sequence@K' of a batch's samples, for error messages."""
    out = []
    for i in index.tolist():
        s = data.shards.samples[i]
        out.append(f"{s['sequence']}@{s['k']}")
    return ", ".join(out)


def ranks_failed(finite: bool, dist: "Distributed", dev: torch.device) -> list[int]:
    """The ranks whose loss was not finite at this step (every rank learns it at once, so
    that none waits for a peer that stopped: one small all-gather per step)."""
    if dist.world == 1:
        return [] if finite else [0]
    flag = torch.tensor([1.0 if finite else 0.0], device=dev)
    flags = [torch.zeros_like(flag) for _ in range(dist.world)]
    torch.distributed.all_gather(flags, flag)
    return [r for r, f in enumerate(flags) if f.item() == 0.0]


def epoch_batches(data: FixedSizePairs, cfg: TrainConfig, epoch: int, dist: Distributed) -> dict:
    """The DataLoader's batching of one epoch: whole runs of consecutive pairs when the
    data has runs (``cfg.run_batches``), else shuffled pairs in batches of
    ``cfg.batch_size`` (split over the ranks under DDP), collated into ``PairBatch``es."""
    if data.runs is not None:
        return {
            "batch_sampler": RunBatches(data.runs, cfg.seed, epoch, dist.rank, dist.world, cfg.runs_per_batch),
            "collate_fn": collate_pairs,
        }
    if dist.world > 1:
        sampler = torch.utils.data.DistributedSampler(
            data, num_replicas=dist.world, rank=dist.rank, shuffle=True, seed=cfg.seed
        )
        sampler.set_epoch(epoch)
    else:
        g = torch.Generator().manual_seed(cfg.seed * ORDER_SEED_PRIME + epoch)
        sampler = torch.utils.data.RandomSampler(data, generator=g)
    return {"batch_size": cfg.batch_size, "sampler": sampler, "drop_last": False, "collate_fn": collate_pairs}


def train_epoch(
    net,
    state: TrainState,
    data: FixedSizePairs,
    cfg: TrainConfig,
    dev: torch.device,
    dist: Distributed,
    amp: str = "off",
    progress: bool = True,
) -> dict:
    """One epoch; stops with TrainingError at the first non-finite loss."""

    epoch = state.epoch
    data.set_epoch(epoch)
    loader = torch.utils.data.DataLoader(
        data, **epoch_batches(data, cfg, epoch, dist), num_workers=cfg.num_workers, pin_memory=dev.type == "cuda"
    )
    noise = torch.Generator(device=dev).manual_seed(cfg.seed * NOISE_SEED_PRIME + epoch * EPOCH_SEED_PRIME + dist.rank)
    autocast = _autocast(dev, amp)
    scaler = torch.amp.GradScaler(dev.type, enabled=amp == "fp16" and dev.type == "cuda")
    total = cfg.epochs * len(data)
    net.train()
    losses, seen, t0 = [], 0, time.perf_counter()
    bar = tqdm(loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not progress or dist.rank != 0, leave=False)
    for batch in bar:
        index = batch.index
        batch = batch.to(dev, non_blocking=True)
        for group in state.opt.param_groups:
            group["lr"] = cosine_lr(cfg.lr, state.samples_seen, total)
        with autocast:
            loss = model_loss(net, batch, cfg, noise)
        finite = bool(torch.isfinite(loss.detach()))
        failed = ranks_failed(finite, dist, dev)
        if not finite:
            cause = (
                f"the learning rate lr = {cfg.lr:g} is the likely cause (above {SUSPECT_LR:g})"
                if cfg.lr > SUSPECT_LR
                else "check these shards for NaN or inf values"
            )
            raise TrainingError(
                f"non-finite loss ({float(loss)}) at epoch {epoch + 1}, step {state.step + 1}"
                f"{f' on rank {dist.rank}' if dist.world > 1 else ''}, in the batch of samples "
                f"{batch_names(data, index)}; {cause}"
            )
        if failed:
            raise TrainingError(
                f"rank {failed[0]} hit a non-finite loss at epoch {epoch + 1}, step {state.step + 1}; "
                f"rank {dist.rank} stops with it (rank {failed[0]}'s message names the samples)"
            )
        state.opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(state.opt)
        scaler.update()
        state.step += 1
        state.samples_seen += len(index) * dist.world
        losses.append(float(loss.detach()))
        seen += len(index)
        bar.set_postfix(loss=f"{losses[-1]:.3e}", samples_s=f"{seen * dist.world / (time.perf_counter() - t0):.1f}")
    state.epoch = epoch + 1
    return {
        "epoch": state.epoch,
        "step": state.step,
        "loss": float(np.mean(losses)),
        "lr": cosine_lr(cfg.lr, state.samples_seen, total),
        "samples_per_s": seen * dist.world / (time.perf_counter() - t0),
        "device": str(dev),
        "world_size": dist.world,
        "samples_seen": state.samples_seen,
    }


def _autocast(dev: torch.device, amp: str):
    """The autocast context of ``amp`` ('off', 'bf16', 'fp16') on ``dev``."""
    if amp not in AMP_CHOICES:
        raise TrainingError(f"--amp {amp!r}: expected one of {', '.join(AMP_CHOICES)}")
    if amp == "fp16" and dev.type != "cuda":
        raise TrainingError("--amp fp16 needs CUDA; use --amp bf16 on the CPU")
    dtype = torch.bfloat16 if amp == "bf16" else torch.float16
    return torch.autocast(device_type=dev.type, dtype=dtype, enabled=amp != "off")


def validate_epoch(model, cfg: TrainConfig, shards, dev: torch.device) -> dict:
    """Validation metrics of the current weights on ``cfg.val_split`` (at most
    ``cfg.val_max_samples`` pairs, evenly spaced), from the test-time prior
    ``cfg.eval_prior`` as evaluation does, beside the measured Doppler prior alone on the
    same pairs. Logged only: nothing is selected on them."""

    preds = {"model": predictor_for(model, cfg, cfg.eval_prior, cfg.steps, dev)}
    if open_split(shards, cfg.val_split).has_doppler:
        preds["doppler"] = DopplerPrior()
    res = evaluate(
        preds, shards, cfg.val_split, progress=False, max_samples=cfg.val_max_samples, warmup=0, evenly_spaced=True
    )
    model.train()
    out = {}
    for name, prefix in (("model", "val"), ("doppler", "val_doppler")):
        if name in res:
            a = res[name]["aggregate"]
            out.update(
                {
                    f"{prefix}_epe3d_mm": a["epe3d_mm"],
                    f"{prefix}_acc3d_strict": a["acc3d_strict"],
                    f"{prefix}_acc3d_relax": a["acc3d_relax"],
                    f"{prefix}_point_p95_mm": a["point_epe_p95_mm"],
                    f"{prefix}_point_p99_mm": a["point_epe_p99_mm"],
                }
            )
    out["val_samples"] = res["model"]["aggregate"]["samples"]
    # per pair, for intervals over the validation subjects (written to the metrics log only)
    out[VAL_PER_PAIR] = {
        name: [{k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()} for row in r["per_sample"]]
        for name, r in res.items()
    }
    return out


def prepare_run_folder(out_dir: Path, resume: bool, overwrite: bool) -> Path:
    """The checkpoint path of a run folder; refuse to replace an existing run unless
    ``resume`` or ``overwrite`` (which clears its checkpoint and metrics log)."""
    ck = out_dir / CHECKPOINT
    check_log_file(out_dir / METRICS_LOG)
    if ck.exists() and not resume:
        if not overwrite:
            raise TrainingError(
                f"{out_dir}: already holds a run ({CHECKPOINT}); pass --resume to continue it "
                "or --overwrite to start again"
            )
        ck.unlink()
        (out_dir / METRICS_LOG).unlink(missing_ok=True)
        remove_output(out_dir / "eval")
    return ck


def restore(state: TrainState, ck: Path, cfg: TrainConfig, dev: torch.device) -> None:
    """Continue ``state`` from checkpoint ``ck`` (read onto the CPU, then moved)."""
    saved = load_checkpoint(ck)
    conflict = resume_conflict(from_dict(saved["config"]), cfg)
    if conflict:
        raise TrainingError(
            f"{ck}: cannot resume with another {conflict}; only {', '.join(RESUMABLE_FIELDS)} may change on resume"
        )
    if saved.get("train_data") and state.data_id and saved["train_data"] != state.data_id:
        raise TrainingError(
            f"{ck}: cannot resume on other training data: --shards holds other train pairs than "
            "the run was trained on; pass the same shards, or train a new run"
        )
    try:
        state.model.load_state_dict(saved["model"])
    except RuntimeError as exc:
        raise TrainingError(
            f"{ck}: the checkpoint's weights do not fit its config ({str(exc).splitlines()[0]})"
        ) from None
    state.epoch, state.step, state.samples_seen = (_counter(ck, saved, key) for key in RESUME_COUNTERS)
    try:
        state.opt.load_state_dict(saved["optimizer"])  # moves the moments to the parameters' device
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError, AttributeError) as exc:
        raise TrainingError(
            f"{ck}: the checkpoint's optimizer state does not fit the model ({_first_line(exc)})"
        ) from None
    _check_moments(ck, state.opt)
    last = saved.get("last") or None
    if last is not None and not isinstance(last, dict):
        raise TrainingError(f"{ck}: the checkpoint's 'last' metrics are not a mapping")
    state.last = last
    try:
        set_rng_state(saved["rng"], dev)
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError, AttributeError, OverflowError) as exc:
        raise TrainingError(f"{ck}: the checkpoint's random-generator state is not one ({_first_line(exc)})") from None


def _check_moments(ck: Path, opt: torch.optim.Optimizer) -> None:
    """Every loaded optimizer moment shaped as its parameter and finite (``load_state_dict``
    checks only the groups' sizes, and a wrong shape would fail at the first step)."""
    for group in opt.param_groups:
        for param in group["params"]:
            for name, moment in opt.state.get(param, {}).items():
                if not isinstance(moment, torch.Tensor) or moment.ndim == 0:
                    continue
                fault = (
                    f"is shaped {tuple(moment.shape)}, not {tuple(param.shape)} as its parameter"
                    if moment.shape != param.shape
                    else "holds NaN or inf"
                    if not bool(torch.isfinite(moment).all())
                    else None
                )
                if fault:
                    raise TrainingError(f"{ck}: the checkpoint's optimizer moment '{name}' {fault}")


#: The progress counters a resume continues from: each a non-negative integer.
RESUME_COUNTERS = ("epoch", "step", "samples_seen")


def _counter(ck: Path, saved: dict, key: str) -> int:
    """The checkpoint's counter ``key``, or TrainingError naming it when it is not a
    non-negative integer (a resume from samples_seen -1e12 would run the schedule backwards)."""
    value = saved.get(key)
    if type(value) is not int or value < 0:
        raise TrainingError(f"{ck}: the checkpoint's '{key}' is {value!r}, not a non-negative integer")
    return value


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


@dataclass(frozen=True)
class RunFolder:
    """Where a run writes and how it starts: ``checkpoint`` inside ``out_dir``, resumed from
    when ``resume``; training stops after epoch ``stop_after_epoch`` when it is set."""

    out_dir: Path
    checkpoint: Path
    resume: bool = False
    stop_after_epoch: int | None = None


def train(
    shards,
    cfg: TrainConfig,
    out_dir,
    options: RunOptions = RunOptions(),
    *,
    resume: bool = False,
    overwrite: bool = False,
    stop_after_epoch: int | None = None,
) -> dict:
    """Train ``cfg.method`` on the 'train' split of ``shards``; checkpoints
    ``out_dir/checkpoint.pt`` after every epoch. ``resume`` continues from it exactly
    (same losses as an uninterrupted run), also for more epochs; ``options`` says how the
    run executes (device, mixed precision, progress). Returns the final epoch's metrics."""
    dist, dev = start_distributed(options.device)
    out_dir = Path(out_dir)
    lock = OutputFolder(out_dir, command="diff-model train") if dist.rank == 0 else contextlib.nullcontext()
    try:
        with lock:
            ck = prepare_run_folder(out_dir, resume, overwrite) if dist.rank == 0 else out_dir / CHECKPOINT
            return _train_in(shards, cfg, RunFolder(out_dir, ck, resume, stop_after_epoch), options, dev, dist)
    finally:
        if dist.world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def check_val_split(shards, cfg: TrainConfig) -> None:
    """A ``val_split`` the shards hold pairs of, checked before the first epoch (it is first
    read after one, hours into a paper run)."""
    if not cfg.val_split:
        return
    splits = Counter(smp["split"] for smp in load_index(Path(shards))["samples"])
    if not splits[cfg.val_split]:
        held = ", ".join(f"{name} ({n})" for name, n in sorted(splits.items()))
        raise TrainingError(
            f"config field val_split = {cfg.val_split!r}: {shards} holds no pairs of that split (it holds {held})"
        )
    open_split(shards, cfg.val_split)  # and some of them with points in both frames


def check_part_labels(split, cfg: TrainConfig) -> None:
    """A segmentation head must have as many classes as the shards have part names."""
    if cfg.model.parts == 0:
        return
    names = split.attrs().part_names
    if len(names) != cfg.model.parts:
        raise TrainingError(
            f"{split.out_dir}: the shards name {len(names)} parts, but "
            f"config field model.parts = {cfg.model.parts}; set model.parts to {len(names)}"
        )


#: Open files a training process holds before its data loader starts (measured: 7 through
#: the Python API; the command line, CUDA and the shards' files add to it).
OPEN_FILES_BASE = 64
#: Open files each data-loader worker costs: torch passes every batch tensor between processes
#: as a file descriptor, up to 2 batches (``prefetch_factor``) of up to 17 tensors (``PairBatch``)
#: per worker in flight, plus its pipes. Measured: 44 open with 2 workers of 9-tensor batches.
OPEN_FILES_PER_WORKER = 48


def ensure_open_files(num_workers: int) -> None:
    """Raise this process's open-file limit to what ``num_workers`` loader workers need,
    within the hard limit; TrainingError when the hard limit is too low. Without it, a low
    limit (``ulimit -n 20``) ends in a worker's traceback, or a hang when a worker cannot
    send its batch (seen at 32)."""
    need = OPEN_FILES_BASE + OPEN_FILES_PER_WORKER * num_workers
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if num_workers == 0 or soft == resource.RLIM_INFINITY or soft >= need:
        return
    if hard != resource.RLIM_INFINITY and hard < need:
        raise TrainingError(
            f"--num-workers {num_workers}: the open-file limit is {hard} (ulimit -n), and {num_workers} data-loader "
            f"workers need about {need} (torch passes each batch tensor as a file descriptor): raise the limit "
            f"or pass --num-workers {max(0, (hard - OPEN_FILES_BASE) // OPEN_FILES_PER_WORKER)}"
        )
    resource.setrlimit(resource.RLIMIT_NOFILE, (need, hard))


def _train_in(
    shards, cfg: TrainConfig, run: RunFolder, options: RunOptions, dev: torch.device, dist: Distributed
) -> dict:
    ensure_open_files(cfg.num_workers)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)
    train_split = open_split(shards, "train", in_memory=split_bytes(shards, "train") <= IN_MEMORY_LIMIT_BYTES)
    if METHODS[cfg.method].uses_prior:
        require_prior(train_split, cfg.prior)
    check_part_labels(train_split, cfg)
    check_val_split(shards, cfg)
    run_length = cfg.batch_size // cfg.runs_per_batch
    runs = pair_runs(train_split.samples[: cfg.max_train_samples], run_length) if cfg.run_batches else None
    data = FixedSizePairs(
        train_split,
        cfg.n_points,
        cfg.seed,
        cfg.max_train_samples,
        cfg.augment,
        window_offsets=cfg.model.window_offsets,
        labels=cfg.seg_weight > 0,
        runs=runs,
    )
    model = build_model(cfg).to(dev)
    state = TrainState(model, make_optimizer(model, cfg), data_id=train_data_id(train_split))
    if run.resume and run.checkpoint.exists():
        restore(state, run.checkpoint, cfg, dev)
    if options.compile_decoder and hasattr(model, "decoder"):
        model.decoder.compile()
    net, first_epoch = model, state.epoch
    if dist.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    while state.epoch < cfg.epochs and not _flat_now(run, cfg, state.epoch, dist):
        last = train_epoch(net, state, data, cfg, dev, dist, options.amp, options.progress)
        if dist.world > 1:
            last["ranks_weight_spread"] = ranks_weight_spread(model)
        if cfg.val_split and dist.rank == 0:
            last.update(validate_epoch(model, cfg, shards, dev))
        per_pair = last.pop(VAL_PER_PAIR, None)
        state.last = last
        if dist.rank == 0:
            save_checkpoint(run.checkpoint, state, cfg, dev)
            logged = dict(last, **({VAL_PER_PAIR: per_pair} if per_pair else {}))
            append_line(run.out_dir / METRICS_LOG, json.dumps(logged))
            if options.progress:
                val = (
                    f", val EPE3D {last['val_epe3d_mm']:.2f} mm (Doppler prior "
                    f"{last.get('val_doppler_epe3d_mm', float('nan')):.2f})"
                    if "val_epe3d_mm" in last
                    else ""
                )
                print(
                    f"epoch {state.epoch}/{cfg.epochs}: loss {last['loss']:.4e}, "
                    f"{last['samples_per_s']:.1f} samples/s{val}"
                )
        if run.stop_after_epoch is not None and state.epoch >= run.stop_after_epoch:
            break
    if dist.world > 1:
        barrier(dev)
    return dict(state.last or {}, epochs_run=state.epoch - first_epoch)


def curve_flattened(run_dir: Path, cfg: TrainConfig, epoch: int) -> bool:
    """Whether ``cfg.stop_when_flat`` ends the run in ``run_dir`` after ``epoch``: the
    validation curve of its metrics log, up to that epoch, has flattened
    (``intervals.flattened``)."""
    log_path = Path(run_dir) / METRICS_LOG
    if not cfg.stop_when_flat or not log_path.exists():
        return False
    log = [json.loads(x) for x in log_path.read_text().splitlines() if x.strip()]
    return flattened([e for e in log if e.get("epoch", 0) <= epoch], cfg.stop_when_flat, cfg.flat_window)


def _flat_now(run: RunFolder, cfg: TrainConfig, epoch: int, dist: Distributed) -> bool:
    """``curve_flattened`` as rank 0 reads it, the same on every rank; says so when it stops."""
    flat = dist.rank == 0 and curve_flattened(run.out_dir, cfg, epoch)
    if dist.world > 1:
        box = [flat]
        torch.distributed.broadcast_object_list(box, src=0)
        flat = box[0]
    if flat and dist.rank == 0:
        print(
            f"validation curve flat: the last {cfg.stop_when_flat} epochs did not lower the validation EPE3D "
            f"(mean of {cfg.flat_window} epoch(s)) beyond its interval; stopping after epoch {epoch} of {cfg.epochs}"
        )
    return flat


def is_finished(run_dir: Path, cfg: TrainConfig) -> bool:
    """Whether ``run_dir`` holds a checkpoint trained for at least ``cfg.epochs``, or
    stopped where its validation curve flattened (``cfg.stop_when_flat``)."""
    ck = Path(run_dir) / CHECKPOINT
    if not ck.exists():
        return False
    epoch = load_checkpoint(ck)["epoch"]
    return epoch >= cfg.epochs or curve_flattened(run_dir, cfg, epoch)


def train_unless_finished(
    shards, cfg: TrainConfig, run_dir: Path, label: str = "", options: RunOptions = RunOptions()
) -> dict | None:
    """Train into ``run_dir`` unless it already finished ``cfg.epochs`` (then None);
    an interrupted run resumes from its last checkpoint."""
    run_dir = Path(run_dir)
    if is_finished(run_dir, cfg):
        return None
    ck = run_dir / CHECKPOINT
    if label:
        print(f"[train] {label}" + (" (resuming)" if ck.exists() else ""))
    t = time.perf_counter()
    last = train(shards, cfg, run_dir, options, resume=ck.exists())
    last["train_seconds"] = time.perf_counter() - t
    return last
