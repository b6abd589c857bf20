"""Training: AdamW with a cosine schedule, exact resume from epoch checkpoints, a JSON-lines
metrics log, and multi-process data parallel training under torchrun."""
from __future__ import annotations

import json
import os
import random
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from .config import TrainConfig, from_dict
from .data import FixedSizePairs, open_split, require_prior
from .flow_matching import DiFF, flow_matching_loss

CHECKPOINT = "checkpoint.pt"


def pick_device(device: str | None = None) -> torch.device:
    if device:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def build_model(cfg: TrainConfig) -> torch.nn.Module:
    """DiFF, or the FLOT baseline when ``cfg.method == 'flot'``."""
    if cfg.method == "flot":
        from .baselines import FLOT

        return FLOT()
    return DiFF(cfg.model)


def model_loss(net, batch: dict, cfg: TrainConfig, generator=None) -> torch.Tensor:
    """The training loss of ``cfg.method``."""
    if cfg.method == "flot":
        from .baselines import flot_loss

        return flot_loss(net, batch)
    return flow_matching_loss(net, batch, cfg, generator)


def save_checkpoint(path: Path, model, opt, sched, epoch: int, step: int, cfg: TrainConfig) -> None:
    state = {"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
             "epoch": epoch, "step": step, "config": cfg.to_dict(),
             "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, map_location="cpu") -> dict:
    try:
        return torch.load(path, map_location=map_location, weights_only=False)
    except FileNotFoundError:
        raise ValueError(f"{path}: checkpoint not found") from None
    except Exception as exc:
        raise ValueError(f"{path}: not a readable checkpoint ({exc})") from None


def model_from_checkpoint(path: Path, cfg: TrainConfig | None = None, device="cpu") -> tuple[torch.nn.Module, TrainConfig]:
    """Rebuild the model of a checkpoint; a config that does not fit it is a clear error."""
    state = load_checkpoint(path, device)
    ck_cfg = from_dict(state["config"])
    cfg = cfg or ck_cfg
    model = build_model(cfg)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as exc:
        first = str(exc).splitlines()[0]
        raise ValueError(f"{path}: checkpoint does not fit the config ({first}); it was trained with "
                         f"model={asdict(ck_cfg.model)}") from None
    return model.to(device).eval(), cfg


def _distributed() -> tuple[int, int]:
    ws = int(os.environ.get("WORLD_SIZE", "1"))
    if ws > 1 and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend)
    rank = torch.distributed.get_rank() if ws > 1 else 0
    return rank, ws


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    """AdamW, as the fused single-kernel implementation where this torch has it for the
    parameters' device (one pass per step instead of a handful of ops per parameter)."""
    try:
        return torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)


def train(shards, cfg: TrainConfig, out_dir, resume: bool = False, device: str | None = None,
          progress: bool = True, stop_after_epoch: int | None = None) -> dict:
    """Train DiFF on the 'train' split of ``shards``; checkpoints ``out_dir/checkpoint.pt``
    after every epoch. ``resume`` continues from it exactly (same losses as an
    uninterrupted run). Returns the final epoch's metrics."""
    from tqdm import tqdm

    rank, world = _distributed()
    dev = pick_device(device)
    if world > 1 and dev.type == "cuda":
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    out_dir = Path(out_dir)
    if rank == 0:
        out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)
    train_split = open_split(shards, "train")
    if cfg.method == "diff":
        require_prior(train_split, cfg.prior)
    data = FixedSizePairs(train_split, cfg.n_points, cfg.seed, cfg.max_train_samples, cfg.augment)
    model = build_model(cfg).to(dev)
    opt = make_optimizer(model, cfg)
    per_rank = int(np.ceil(len(data) / world))
    steps_per_epoch = max(1, int(np.ceil(per_rank / cfg.batch_size)))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs * steps_per_epoch)
    start_epoch, step = 0, 0
    ck = out_dir / CHECKPOINT
    if resume and ck.exists():
        state = load_checkpoint(ck, dev)
        if from_dict(state["config"]) != cfg:
            raise ValueError(f"{ck}: the checkpoint was trained with another config; resume with the same one")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        start_epoch, step = state["epoch"], state["step"]
        torch.set_rng_state(state["rng"]["torch"])
        np.random.set_state(state["rng"]["numpy"])
        random.setstate(state["rng"]["python"])
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    log_path = out_dir / "metrics.jsonl"
    last = {}
    for epoch in range(start_epoch, cfg.epochs):
        data.set_epoch(epoch)
        if world > 1:
            sampler = torch.utils.data.DistributedSampler(data, num_replicas=world, rank=rank, shuffle=True, seed=cfg.seed)
            sampler.set_epoch(epoch)
        else:
            g = torch.Generator().manual_seed(cfg.seed * 100003 + epoch)
            sampler = torch.utils.data.RandomSampler(data, generator=g)
        loader = torch.utils.data.DataLoader(data, batch_size=cfg.batch_size, sampler=sampler,
                                             num_workers=cfg.num_workers, drop_last=False)
        noise = torch.Generator(device=dev).manual_seed(cfg.seed * 7919 + epoch * 104729 + rank)
        net.train()
        losses, seen, t0 = [], 0, time.perf_counter()
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not progress or rank != 0, leave=False)
        for batch in bar:
            batch = {k: v.to(dev) for k, v in batch.items()}
            loss = model_loss(net, batch, cfg, noise)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            losses.append(float(loss.detach()))
            seen += batch["pc1"].shape[0]
            rate = seen * world / (time.perf_counter() - t0)
            bar.set_postfix(loss=f"{losses[-1]:.3e}", samples_s=f"{rate:.1f}")
        last = {"epoch": epoch + 1, "step": step, "loss": float(np.mean(losses)), "lr": sched.get_last_lr()[0],
                "samples_per_s": seen * world / (time.perf_counter() - t0), "device": str(dev), "world_size": world}
        if rank == 0:
            save_checkpoint(ck, model, opt, sched, epoch + 1, step, cfg)
            with open(log_path, "a") as f:
                f.write(json.dumps(last) + "\n")
            if progress:
                print(f"epoch {epoch + 1}/{cfg.epochs}: loss {last['loss']:.4e}, {last['samples_per_s']:.1f} samples/s")
        if stop_after_epoch is not None and epoch + 1 >= stop_after_epoch:
            break
    if world > 1:
        torch.save(model.state_dict(), out_dir / f"final_rank{rank}.pt")
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    return last
