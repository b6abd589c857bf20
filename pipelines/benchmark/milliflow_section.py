"""The benchmark's milliFlow-format section: the same pairs in milliFlow's release
format, imported, and DiFF trained on them from the oracle radial prior (the paper's
Table I) and from Gaussian noise."""

from __future__ import annotations

from pathlib import Path

from diff_model.config import RunOptions, load_config
from diff_model.evaluation.evaluate import evaluate
from diff_model.predict.baselines import NearestTarget, ZeroFlow
from diff_model.predict.predictors import DiFFPredictor
from diff_model.training.checkpoint import CHECKPOINT, model_from_checkpoint
from diff_model.training.loop import train_unless_finished
from mmflow_data.milliflow import import_milliflow
from mmflow_data.synth.milliflow_fixture import write_fixture


def milliflow_section(out: Path, shards: Path, epochs: int | None, seed: int, progress: bool) -> dict:
    """DiFF on the milliFlow format: the oracle radial prior (the paper's Table I) and Gaussian."""
    raw, mf = out / "milliflow_raw", out / "milliflow_shards"
    if not (mf / "index.json").exists():
        write_fixture(shards, raw, max_points=100, seed=seed)
        import_milliflow(raw, mf, progress=progress)
    preds = {}
    cfg = None
    for prior in ("radial_gt", "gaussian"):
        cfg = load_config("milliflow", epochs=epochs, seed=seed, prior=prior, eval_prior=prior)
        run = out / "runs" / f"milliflow_{prior}"
        train_unless_finished(
            mf, cfg, run, f"train DiFF on the milliFlow format, prior {prior}", RunOptions(progress=progress)
        )
        model, mcfg = model_from_checkpoint(run / CHECKPOINT)
        p = DiFFPredictor(model, mcfg, prior)
        preds[p.name if prior != "gaussian" else "DiFF (no Doppler: Gaussian start)"] = p
    preds.update({"zero": ZeroFlow(), "nearest": NearestTarget()})
    res = evaluate(preds, mf, "test", progress=progress)
    return {"epochs": cfg.epochs, "methods": {k: v["aggregate"] for k, v in res.items()}}
