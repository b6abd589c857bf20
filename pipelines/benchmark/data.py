"""The benchmark's data: the synthetic root (made once), its shards and the annotation's
own error against the synthetic truth."""

from __future__ import annotations

import shutil
from pathlib import Path

import click

from mmflow_data.files import atomic_write
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.stats import fidelity_decomposition, groundtruth_fidelity
from mmflow_data.synth import synthesize
from mmflow_data.synth.write import validation_splits

from .plan import BenchmarkPlan

#: The pairs the annotation's own error is measured on, evenly spaced over the root.
FIDELITY_PAIRS = 300


def make_benchmark_data(out: Path, plan: BenchmarkPlan, progress: bool, fidelity: bool = True) -> dict:
    """The synthetic root (made once), its shards and, with ``fidelity``, the annotation's
    own error against the synthetic truth (FIDELITY_PAIRS pairs; an extension, which keeps the
    published one, skips it); what results.json says of them."""
    raw, shards, scfg = out / "raw", out / "shards", plan.synth_config()
    synth = synthesise_once(out, raw, shards, scfg, progress)
    click.echo("[benchmark] prepare shards")
    cfg = PrepareConfig(annotate=plan.annotate_config(), split=str(write_split(out, scfg)))
    prep = prepare(raw, shards, cfg, progress=progress)
    dataset = {
        "train_subjects": plan.train_subjects,
        "test_subjects": plan.test_subjects,
        "frames": plan.frames,
        "test_frames": plan.test_frames or plan.frames,
        "seed": plan.seed,
        "samples": prep["splits"],
    }
    if not fidelity:
        return {"dataset": dataset, "synth": synth}
    click.echo("[benchmark] ground-truth fidelity against the synthetic truth")
    return {
        "dataset": dataset,
        "synth": synth,
        "groundtruth_fidelity": groundtruth_fidelity(raw, cfg, max_pairs=FIDELITY_PAIRS),
        "fidelity_decomposition": fidelity_decomposition(raw, cfg, max_pairs=FIDELITY_PAIRS),
    }


def write_split(out: Path, scfg) -> Path:
    """The split file of the benchmark's root: train subjects train, test/lab1 test, the
    VAL_SCENE subjects val."""

    return atomic_write(out / "split.json", validation_splits(scfg))


def synthesise_once(out: Path, raw: Path, shards: Path, scfg, progress: bool) -> dict | None:
    """The synthetic root, made once per benchmark folder (``raw.done`` marks it)."""

    stamp = out / "raw.done"
    if stamp.exists():
        return None
    click.echo("[benchmark] synthesise the dataset")
    syn = synthesize(raw, scfg, overwrite=True, progress=progress)
    shutil.rmtree(shards, ignore_errors=True)
    stamp.write_text("ok\n")
    return syn
