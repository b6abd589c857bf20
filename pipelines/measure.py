"""What the recipes measure besides their tables, on the compute side: the machine a run
ran on and a trained model's output scale. Rendering never imports this module."""

from __future__ import annotations

import platform
import subprocess
from pathlib import Path

import numpy as np
import torch

from diff_model.data.pairs import open_split
from diff_model.evaluation.intervals import paired_ratio_interval
from diff_model.predict.methods import predictor_for
from diff_model.training.checkpoint import model_from_checkpoint


def machine_info() -> dict:
    """Where a run ran: the platform, the device (a GPU's name, or the CPU and its threads),
    the torch and Python versions and the git commit (None outside a checkout)."""
    try:
        commit = (
            subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"],
                capture_output=True,
                text=True,
                cwd=Path(__file__).parent,
                timeout=10,
            ).stdout.strip()
            or None
        )
    except Exception:
        commit = None
    dev = torch.cuda.get_device_name(0) if torch.cuda.is_available() else f"cpu ({torch.get_num_threads()} threads)"
    return {
        "machine": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "device": dev,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "git_commit": commit,
    }


def output_scale(run_dir: Path, shards: Path, split: str, pairs: int = 60, steps: int | None = None) -> dict:
    """Mean |predicted flow| / mean |ground truth| of the run's last checkpoint on up to
    ``pairs`` evenly spaced pairs of ``split`` (1.0 when the output has the right scale),
    sampled with ``steps`` Euler steps (default: the config's): {value, ci95 (paired over
    the split's subjects), pairs}."""
    model, cfg = model_from_checkpoint(run_dir / "checkpoint.pt")
    pred = predictor_for(model, cfg, cfg.eval_prior, steps)
    ds = open_split(shards, split, window_offsets=getattr(pred, "window_offsets", ()))
    p, g, subjects = [], [], []
    for i in np.linspace(0, len(ds) - 1, min(pairs, len(ds))).round().astype(int):
        s = ds[int(i)]
        ok = s["flow_valid"]
        p.append(float(np.linalg.norm(pred.predict(s)[ok], axis=1).mean()))
        g.append(float(np.linalg.norm(s["flow"][ok], axis=1).mean()))
        subjects.append(s["sequence"])
    return {"value": float(np.mean(p) / np.mean(g)), "ci95": paired_ratio_interval(p, g, subjects), "pairs": len(p)}
