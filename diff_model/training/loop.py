"""Training: AdamW with a cosine schedule over samples seen, exact resume from epoch
checkpoints (also extendable to more epochs), a JSON-lines metrics log and TensorBoard
event files of the same numbers, mixed precision
on CUDA, and data parallel training under torchrun (one process per GPU, any number of
nodes; gloo on the CPU).

Checkpoints hold only tensors and plain Python values (no pickled objects) and are read
with ``torch.load(weights_only=True)`` onto the CPU, then moved to the device.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import resource
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from diff_model.config import AMP_CHOICES, CONFIGS, RunOptions, TrainConfig, from_saved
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
from diff_model.evaluation.evaluate import eval_samples, evaluate
from diff_model.evaluation.intervals import VAL_PER_PAIR, flattened
from diff_model.evaluation.metrics import segmentation_accuracy
from diff_model.flow_matching import seeded_generator
from diff_model.predict.baselines import DopplerPrior
from diff_model.predict.methods import METHODS, build_model, model_loss_terms, predictor_for
from diff_model.training.checkpoint import (
    CHECKPOINT,
    TrainingError,
    TrainState,
    load_checkpoint,
    restore,
    resume_conflict,
    save_checkpoint,
    train_data_id,
)
from diff_model.training.distributed import (
    Distributed,
    barrier,
    ranks_failed,
    ranks_values,
    ranks_weight_spread,
    start_distributed,
)
from diff_model.training.events import EVENTS_DIR, EventLog, epoch_scalars, run_text, step_scalars, tensorboard_api
from diff_model.training.schedule import cosine_lr, make_optimizer
from mmflow_data.files import OutputFolder, append_line, check_log_file, real, refuse_overlap, remove_output
from mmflow_data.manifest import source_commit
from mmflow_data.shards import ShardDataset, load_index

METRICS_LOG = "metrics.jsonl"


#: A learning rate above this (Adam) makes a diverging loss more likely than bad data.
SUSPECT_LR = 0.1


#: Per-epoch seeds of the data order and of the start-state noise: the config seed
#: times a large prime plus the epoch (times another prime) keeps every (seed, epoch,
#: rank) stream distinct; the primes are arbitrary but fixed, so runs reproduce.
ORDER_SEED_PRIME, NOISE_SEED_PRIME, EPOCH_SEED_PRIME = 100003, 7919, 104729


def batch_names(data: FixedSizePairs, index: torch.Tensor) -> str:
    """'sequence@K' of a batch's samples, for error messages."""
    out = []
    for i in index.tolist():
        s = data.shards.samples[i]
        out.append(f"{s['sequence']}@{s['k']}")
    return ", ".join(out)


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


#: The config values that scale what the network sees or how far a step moves it: with
#: finite shards (every shard is checked for NaN and inf when written), a non-finite loss
#: comes from one of these.
SCALE_FIELDS = ("lr", "alpha", "sigma", "model.flow_scale_m", "model.power_offset", "model.power_scale")


def non_finite_cause(cfg: TrainConfig) -> str:
    """What a non-finite loss most likely comes from, naming the config values: a learning
    rate above SUSPECT_LR, else whichever scale differs from the named config's."""
    if cfg.lr > SUSPECT_LR:
        return f"the learning rate lr = {cfg.lr:g} is the likely cause (above {SUSPECT_LR:g})"
    base = CONFIGS.get(cfg.name)

    def value(config, name):
        return getattr(config.model, name[6:]) if name.startswith("model.") else getattr(config, name)

    changed = [n for n in SCALE_FIELDS if base is None or value(cfg, n) != value(base, n)]
    if changed:
        named = ", ".join(f"{n} = {value(cfg, n):g}" for n in changed)
        return f"the likely cause is a config value changed from config {cfg.name!r}: {named}"
    return f"the config's scales are those of config {cfg.name!r}; check these shards with 'mmflow stats'"


def train_epoch(
    net,
    state: TrainState,
    data: FixedSizePairs,
    cfg: TrainConfig,
    dev: torch.device,
    dist: Distributed,
    amp: str = "off",
    progress: bool = True,
    events: EventLog | None = None,
) -> dict:
    """One epoch; stops with TrainingError at the first non-finite loss. Every
    ``cfg.log_every`` steps a step record (``step_record``) joins the epoch's ``steps``
    and, with ``events``, the TensorBoard log."""

    epoch = state.epoch
    data.set_epoch(epoch)
    loader = torch.utils.data.DataLoader(
        data, **epoch_batches(data, cfg, epoch, dist), num_workers=cfg.num_workers, pin_memory=dev.type == "cuda"
    )
    noise = seeded_generator(dev, cfg.seed * NOISE_SEED_PRIME + epoch * EPOCH_SEED_PRIME + dist.rank)
    autocast = _autocast(dev, amp)
    scaler = state.scaler if state.scaler is not None else make_scaler(dev, amp)
    total = cfg.epochs * len(data)
    net.train()
    losses, steps, seen, t0 = [], [], 0, time.perf_counter()
    bar = tqdm(loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not progress or dist.rank != 0, leave=False)
    for batch in bar:
        index = batch.index
        batch = batch.to(dev, non_blocking=True)
        lr = cosine_lr(cfg.lr, state.samples_seen, total)
        for group in state.opt.param_groups:
            group["lr"] = lr
        with autocast, nondeterminism_named():
            terms = model_loss_terms(net, batch, cfg, noise)
        loss = terms.total
        finite = bool(torch.isfinite(loss.detach()))
        failed = ranks_failed(finite, dist, dev)
        if not finite:
            cause = non_finite_cause(cfg)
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
        with nondeterminism_named():
            scaler.scale(loss).backward()
        scaler.step(state.opt)
        scaler.update()
        state.step += 1
        state.samples_seen += len(index) * dist.world
        losses.append(float(loss.detach()))
        seen += len(index)
        samples_s = seen * dist.world / (time.perf_counter() - t0)
        bar.set_postfix(loss=f"{losses[-1]:.3e}", samples_s=f"{samples_s:.1f}")
        if state.step % cfg.log_every == 0:
            steps.append(step_record(state.step, losses[-1], terms.parts, lr, samples_s))
            if events is not None:
                events.scalars(state.step, step_scalars(steps[-1]))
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
        "steps": steps,
    }


def step_record(step: int, loss: float, parts: dict, lr: float, samples_per_s: float) -> dict:
    """What a training step logs: its step (1 for the first), loss and the loss's parts
    (``LossTerms.parts``), the learning rate it used, and samples/s over the epoch so far
    (all ranks)."""
    return {
        "step": step,
        "loss": loss,
        **{k: float(v.detach()) for k, v in parts.items()},
        "lr": lr,
        "samples_per_s": samples_per_s,
    }


@contextlib.contextmanager
def nondeterminism_named():
    """torch's error for an op without a deterministic kernel under ``--deterministic``, as
    one line."""
    try:
        yield
    except RuntimeError as exc:
        if "does not have a deterministic implementation" not in str(exc):
            raise
        op = str(exc).split(" does not have", 1)[0].strip()
        raise TrainingError(
            f"--deterministic: {op} has no deterministic kernel on this device; run without --deterministic"
        ) from None


def make_scaler(dev: torch.device, amp: str) -> torch.amp.GradScaler:
    """The run's loss scaler: enabled for fp16 on CUDA only. One a run, saved in its
    checkpoint, so its scale carries over from epoch to epoch and through a resume."""
    return torch.amp.GradScaler(dev.type, enabled=amp == "fp16" and dev.type == "cuda")


def _autocast(dev: torch.device, amp: str):
    """The autocast context of ``amp`` ('off', 'bf16', 'fp16') on ``dev``."""
    if amp not in AMP_CHOICES:
        raise TrainingError(f"--amp {amp!r}: expected one of {', '.join(AMP_CHOICES)}")
    if amp == "fp16" and dev.type != "cuda":
        raise TrainingError("--amp fp16 needs CUDA; use --amp bf16 on the CPU")
    if amp == "bf16" and dev.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise TrainingError(
            f"--amp bf16: {torch.cuda.get_device_name(dev)} has no bfloat16 support; use --amp fp16 or --amp off"
        )
    dtype = torch.bfloat16 if amp == "bf16" else torch.float16
    return torch.autocast(device_type=dev.type, dtype=dtype, enabled=amp != "off")


def validate_epoch(model, cfg: TrainConfig, shards, dev: torch.device) -> dict:
    """Validation metrics of the current weights on ``cfg.val_split`` (at most
    ``cfg.val_max_samples`` pairs, evenly spaced), from the test-time prior
    ``cfg.eval_prior`` as evaluation does, beside the measured Doppler prior alone on the
    same pairs. Logged only: nothing is selected on them."""

    preds = {"model": predictor_for(model, cfg, cfg.eval_prior, cfg.steps, dev)}
    if ShardDataset(shards, cfg.val_split).has_doppler:  # the index alone: evaluate opens and checks the files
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
    if cfg.method == "diff-t" and cfg.model.parts:
        out["val_part_accuracy"] = val_part_accuracy(preds["model"], cfg, shards)
    # per pair, for intervals over the validation subjects (written to the metrics log only)
    out[VAL_PER_PAIR] = {
        name: [{k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()} for row in r["per_sample"]]
        for name, r in res.items()
    }
    return out


def val_part_accuracy(predictor, cfg: TrainConfig, shards) -> float:
    """The share (%) of frame K's points whose predicted part is the annotated one, pooled
    over the validation pairs ``validate_epoch`` scores."""
    samples, _ = eval_samples({"model": predictor}, shards, cfg.val_split, cfg.val_max_samples, True)
    names = list(open_split(shards, cfg.val_split).attrs().part_names)
    seg = segmentation_accuracy([predictor.segment(s) for s in samples], [s["part"] for s in samples], names)
    return seg["accuracy"]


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
        remove_output(out_dir / EVENTS_DIR)
    return ck


def events_folder(out_dir: Path, options: RunOptions) -> Path | None:
    """Where a run writes its TensorBoard events: ``options.log_dir``, else ``tb/`` in the
    run folder; None with ``tensorboard`` off."""
    if not options.tensorboard:
        return None
    return Path(options.log_dir) if options.log_dir else out_dir / EVENTS_DIR


@dataclass(frozen=True)
class RunFolder:
    """Where a run writes and how it starts: ``checkpoint`` inside ``out_dir``, resumed from
    when ``resume``; training stops after epoch ``stop_after_epoch`` when it is set; its
    TensorBoard events go to ``events_dir`` (None: none)."""

    out_dir: Path
    checkpoint: Path
    resume: bool = False
    stop_after_epoch: int | None = None
    events_dir: Path | None = None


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
    events_dir = events_folder(out_dir, options) if dist.rank == 0 else None
    try:
        with contextlib.ExitStack() as locks:
            if options.deterministic:
                locks.enter_context(deterministic_algorithms())
            if dist.rank == 0:
                locks.enter_context(OutputFolder(out_dir, command="diff-model train"))
            if events_dir is not None:
                lock_events_folder(locks, events_dir, out_dir, shards)
            ck = prepare_run_folder(out_dir, resume, overwrite) if dist.rank == 0 else out_dir / CHECKPOINT
            run = RunFolder(out_dir, ck, resume, stop_after_epoch, events_dir)
            return _train_in(shards, cfg, run, options, dev, dist)
    finally:
        if dist.world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


#: cuBLAS's workspace setting that its deterministic mode needs (torch's reproducibility notes).
CUBLAS_DETERMINISTIC_WORKSPACE = ":4096:8"


@contextlib.contextmanager
def deterministic_algorithms():
    """torch's deterministic algorithms for the run (``--deterministic``): on CUDA the
    backward of ``gather`` and ``index_add_`` then run without atomic adds, so a resumed
    run repeats an uninterrupted one; on the CPU every kernel here already is."""
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", CUBLAS_DETERMINISTIC_WORKSPACE)
    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before)


def lock_events_folder(locks: contextlib.ExitStack, events_dir: Path, out_dir: Path, shards) -> None:
    """Before a run starts: the tensorboard package is there, the events folder is no input
    (the shards), and one outside the run folder is locked as an output folder of its own."""
    tensorboard_api()
    refuse_overlap(real(events_dir), [real(shards)])
    if real(out_dir) not in (real(events_dir), *real(events_dir).parents):
        locks.enter_context(OutputFolder(events_dir, source=shards, command="diff-model train"))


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
    state = TrainState(
        model, make_optimizer(model, cfg), data_id=train_data_id(train_split), scaler=make_scaler(dev, options.amp)
    )
    found = run.resume and run.checkpoint.exists()
    if found:
        restore(state, run.checkpoint, cfg, dev)
    check_ranks_resumed_alike(run, state, found, dist, dev)
    if dist.world > 1 and dist.rank == 0 and options.progress:
        print(
            f"data parallel over {dist.world} processes: {dist.world} x batch_size {cfg.batch_size} = "
            f"{dist.world * cfg.batch_size} pairs a step at lr {cfg.lr:g} (the config's lr is not scaled with the "
            "number of processes; results depend on it)"
        )
    if options.compile_decoder and hasattr(model, "decoder"):
        model.decoder.compile()
    net, first_epoch = model, state.epoch
    if dist.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    events = open_events(run, cfg, state, data, dist) if run.events_dir is not None else None
    try:
        while state.epoch < cfg.epochs and not _flat_now(run, cfg, state.epoch, dist):
            last = train_epoch(net, state, data, cfg, dev, dist, options.amp, options.progress, events)
            if dist.world > 1:
                last["ranks_weight_spread"] = ranks_weight_spread(model)
            if cfg.val_split and dist.rank == 0:
                last.update(validate_epoch(model, cfg, shards, dev))
            per_pair, steps = last.pop(VAL_PER_PAIR, None), last.pop("steps")
            state.last = last
            if dist.rank == 0:
                save_checkpoint(run.checkpoint, state, cfg, dev)
                log_epoch(run, dict(last, steps=steps, **({VAL_PER_PAIR: per_pair} if per_pair else {})), events)
                if options.progress:
                    print_epoch(last, cfg)
            if run.stop_after_epoch is not None and state.epoch >= run.stop_after_epoch:
                break
    finally:
        if events is not None:
            events.close()
    if dist.world > 1:
        barrier(dev)
    return dict(state.last or {}, epochs_run=state.epoch - first_epoch)


def check_ranks_resumed_alike(run: RunFolder, state: TrainState, found: bool, dist: Distributed, dev) -> None:
    """Every rank resumed from the same place (checkpoint found, epoch, step), or every
    rank stops with one line: a rank that cannot see the checkpoint (nodes without a shared
    filesystem) would otherwise start at epoch 0, and the ranks' collectives would hang."""
    rows = ranks_values([int(found), state.epoch, state.step], dist, dev)
    odd = [r for r, row in enumerate(rows) if row != rows[0]]
    if odd:

        def place(row):
            return f"epoch {row[1]}, step {row[2]}" if row[0] else "no checkpoint (a new run)"

        raise TrainingError(
            f"{run.checkpoint}: rank {odd[0]} resumed from {place(rows[odd[0]])}, rank 0 from {place(rows[0])}; "
            "every rank must read the same checkpoint (on several nodes, put the run folder on a filesystem "
            "they share)"
        )


def open_events(run: RunFolder, cfg: TrainConfig, state: TrainState, data: FixedSizePairs, dist: Distributed):
    """Rank 0's TensorBoard log, continuing after the checkpoint's step; a new run's first
    file also holds its config, commit and data."""
    if dist.rank != 0:
        return None
    events = EventLog(run.events_dir, state.step + 1)
    if state.step == 0:
        counts = {
            "train pairs": len(data),
            "train sequences": len({s["sequence"] for s in data.shards.samples[: len(data)]}),
            "validation split": cfg.val_split or "none",
            "processes": dist.world,
        }
        events.text(0, run_text(cfg, source_commit(), counts))
    return events


def log_epoch(run: RunFolder, line: dict, events: EventLog | None) -> None:
    """An epoch's line of the metrics log, and the same numbers in the TensorBoard log."""
    append_line(run.out_dir / METRICS_LOG, json.dumps(line))
    if events is not None:
        events.scalars(line["step"], epoch_scalars(line))


def print_epoch(last: dict, cfg: TrainConfig) -> None:
    """The terminal's line of an epoch: its loss, speed and validation EPE3D."""
    val = (
        f", val EPE3D {last['val_epe3d_mm']:.2f} mm (Doppler prior "
        f"{last.get('val_doppler_epe3d_mm', float('nan')):.2f})"
        if "val_epe3d_mm" in last
        else ""
    )
    print(f"epoch {last['epoch']}/{cfg.epochs}: loss {last['loss']:.4e}, {last['samples_per_s']:.1f} samples/s{val}")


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
    stopped where its validation curve flattened (``cfg.stop_when_flat``). A checkpoint
    of another config (beyond ``RESUMABLE_FIELDS``) is a TrainingError naming the field:
    taking it as finished would report its model under ``cfg``'s name."""
    ck = Path(run_dir) / CHECKPOINT
    if not ck.exists():
        return False
    saved = load_checkpoint(ck)
    conflict = resume_conflict(from_saved(saved["config"]), cfg)
    if conflict:
        raise TrainingError(
            f"{ck}: holds a run of another config: {conflict}; train into another folder, or remove this one"
        )
    return saved["epoch"] >= cfg.epochs or curve_flattened(run_dir, cfg, saved["epoch"])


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
