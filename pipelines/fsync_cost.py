"""What durable writes cost: ``mmflow prepare`` of a synthetic root and a short training
run, each timed with ``atomic_write``'s fsync on and off (``mmflow_data.files.DURABLE``),
alternating, median of the repeats, each after one untimed run. Writes ``fsync_cost.json`` into ``--out``.

    python -m pipelines.fsync_cost --out pipelines/results/fsync_cost
"""

from __future__ import annotations

import os
import platform
import shutil
import statistics
from dataclasses import replace
from pathlib import Path

import click

from mmflow_data import files
from mmflow_data.errors import GuardedCommand
from mmflow_data.files import OutputFolder, atomic_write

#: The root: sequences and frames of each (about 300 pairs, so prepare writes many shards).
COST_SEQUENCES, COST_FRAMES = 8, 40
#: Training epochs of the timed run (each ends in a checkpoint and a metrics line).
COST_EPOCHS = 3


def with_durability(durable: bool, run):
    """``run`` with ``atomic_write``'s fsync on or off for its duration."""

    def durable_run():
        files.DURABLE = durable
        try:
            run()
        finally:
            files.DURABLE = True

    return durable_run


def alternating(run, repeats: int) -> dict:
    """Median seconds of ``run`` with fsync and without, the two alternating (so that a
    drift of the machine's speed falls on both: ``bench_speed.harness.interleaved_times``)."""
    # deferred: the harness loads torch, which only the measurement needs
    from pipelines.bench_speed.harness import interleaved_times

    both = interleaved_times([with_durability(True, run), with_durability(False, run)], repeats, warmup=0)
    seconds = dict(zip(("fsync", "no_fsync"), both))
    median = {key: statistics.median(v) for key, v in seconds.items()}
    return {**{f"{k}_s": v for k, v in median.items()}, "ratio": median["fsync"] / median["no_fsync"], "runs": seconds}


@click.command(cls=GuardedCommand)
@click.option("--out", type=click.Path(path_type=Path), default=Path("runs/fsync_cost"), show_default=True)
@click.option("--repeats", type=click.IntRange(1, 20), default=5, show_default=True)
def main(out: Path, repeats: int) -> None:
    """Time prepare and a training run with and without fsync."""
    # deferred: the data and model sides load only when the measurement runs
    from diff_model.config import CONFIGS, RunOptions
    from diff_model.training.loop import train
    from mmflow_data.prepare import PrepareConfig, prepare
    from mmflow_data.synth import SynthConfig, synthesize

    with OutputFolder(out, command="pipelines.fsync_cost") as folder:
        scratch = folder.path("scratch")
        raw = scratch / "raw"
        if not raw.exists():
            synth = SynthConfig(train_sequences=COST_SEQUENCES, test_sequences=1, frames=COST_FRAMES, seed=0)
            synthesize(raw, synth, progress=False)

        def prepare_once():
            shutil.rmtree(scratch / "shards", ignore_errors=True)
            prepare(raw, scratch / "shards", PrepareConfig(), progress=False)

        prepare_once()
        cfg = replace(CONFIGS["tiny"], epochs=COST_EPOCHS, max_train_samples=64)

        def train_once():
            shutil.rmtree(scratch / "run", ignore_errors=True)
            train(scratch / "shards", cfg, scratch / "run", RunOptions(progress=False, tensorboard=False))

        train_once()  # untimed: the first run also pays torch's one-off start-up costs

        result = {
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()}",
            "prepare": {"sequences": COST_SEQUENCES + 1, "frames": COST_FRAMES, **alternating(prepare_once, repeats)},
            "train": {"config": "tiny", "epochs": COST_EPOCHS, **alternating(train_once, repeats)},
        }
        shutil.rmtree(scratch)
        atomic_write(folder.path("fsync_cost.json"), result)
    for name in ("prepare", "train"):
        r = result[name]
        click.echo(f"{name}: {r['fsync_s']:.2f} s with fsync, {r['no_fsync_s']:.2f} s without ({r['ratio']:.3f}x)")


if __name__ == "__main__":
    main()
