"""Checkpoints: what a run saves after every epoch and how a resume reads it back, checked field by
field. They hold only tensors and plain Python values (no pickled objects) and are read with
``torch.load(weights_only=True)`` onto the CPU, then moved to the device."""

from __future__ import annotations

import hashlib
import json
import random
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch

from diff_model.config import TrainConfig, from_saved
from diff_model.predict.methods import build_model
from mmflow_data.errors import UserError
from mmflow_data.files import atomic_write

CHECKPOINT = "checkpoint.pt"


#: Format of the checkpoint dict; older checkpoints (pickled RNG state) are refused.
CHECKPOINT_FORMAT = 2


#: The first bytes of a checkpoint: torch.save writes a zip archive (or, in its legacy
#: format, a pickle stream starting with protocol opcode 0x80).
CHECKPOINT_MAGIC = (b"PK\x03\x04", b"\x80")


#: Config fields that only set the run's length or logging: they may change on resume.
RESUMABLE_FIELDS = (
    "epochs",
    "log_every",
    "num_workers",
    "val_split",
    "val_max_samples",
    "stop_when_flat",
    "flat_window",
)


class TrainingError(UserError):
    """Training cannot start or continue; the message says why and where."""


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
        if "weights_only" in str(exc) or "Unpickl" in type(exc).__name__ or "GLOBAL" in str(exc):
            raise TrainingError(
                f"{path}: refused: the file needs more than tensors and plain values to load "
                "(made by an older version of diff-model, or not by diff-model); "
                "nothing in it was run"
            ) from None
        raise TrainingError(f"{path}: not a readable checkpoint ({_first_line(exc)})") from None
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
        "scaler": st.scaler.state_dict() if st.scaler is not None else {},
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
        ck_cfg = from_saved(state["config"])
    except (ValueError, TypeError) as exc:
        raise TrainingError(f"{path}: the checkpoint's config is not valid ({exc})") from None
    cfg = cfg or ck_cfg
    model = build_model(cfg)
    try:
        model.load_state_dict(state["model"])
    except (RuntimeError, TypeError, AttributeError):
        raise TrainingError(
            f"{path}: checkpoint does not fit the config ({weights_fault(model, state['model'])}); it was trained with "
            f"model={asdict(ck_cfg.model)}"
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
    scaler: torch.amp.GradScaler | None = None  # fp16's loss scaler (``loop.make_scaler``), kept across epochs


def restore(state: TrainState, ck: Path, cfg: TrainConfig, dev: torch.device) -> None:
    """Continue ``state`` from checkpoint ``ck`` (read onto the CPU, then moved)."""
    saved = load_checkpoint(ck)
    conflict = resume_conflict(from_saved(saved["config"]), cfg)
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
    except (RuntimeError, TypeError, AttributeError):
        fault = weights_fault(state.model, saved["model"])
        raise TrainingError(f"{ck}: the checkpoint's weights do not fit its config ({fault})") from None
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
    restore_scaler(ck, state.scaler, saved.get("scaler") or {})
    try:
        set_rng_state(saved["rng"], dev)
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError, AttributeError, OverflowError) as exc:
        raise TrainingError(f"{ck}: the checkpoint's random-generator state is not one ({_first_line(exc)})") from None


def restore_scaler(ck: Path, scaler: torch.amp.GradScaler | None, saved: dict) -> None:
    """Continue fp16's loss scale where the checkpoint left it. A checkpoint of a run
    without loss scaling (fp32, bf16) holds none: an fp16 resume then starts the scale
    afresh, as a new run does."""
    if scaler is None or not scaler.is_enabled() or not saved:
        return
    if not isinstance(saved, dict) or not all(isinstance(v, (int, float)) for v in saved.values()):
        raise TrainingError(f"{ck}: the checkpoint's 'scaler' is not a loss scaler's state")
    scale = saved.get("scale")
    if not isinstance(scale, (int, float)) or not (0 < scale < float("inf")):
        raise TrainingError(f"{ck}: the checkpoint's loss scale is {scale!r}, not a finite positive number")
    scaler.load_state_dict(saved)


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


def weights_fault(model: torch.nn.Module, weights) -> str:
    """How saved ``weights`` (a state dict) differ from ``model``'s own, in a few words:
    the first missing, unexpected or differently shaped tensor and how many more."""
    if not isinstance(weights, dict):
        return f"the saved weights are a {type(weights).__name__}, not a state dict"
    own = model.state_dict()
    missing = [k for k in own if k not in weights]
    unexpected = [k for k in weights if k not in own]
    shaped = [
        f"{k} is {tuple(getattr(weights[k], 'shape', ()))} in the checkpoint, {tuple(own[k].shape)} in the model"
        for k in own
        if k in weights and getattr(weights[k], "shape", None) != own[k].shape
    ]
    for what, names in (("missing", missing), ("unexpected", unexpected), ("", shaped)):
        if names:
            more = f" and {len(names) - 1} more" if len(names) > 1 else ""
            return f"{what + ' ' if what else ''}{names[0]}{more}"
    return "its tensors do not load"


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
