"""A few minutes' check of the training path on the machine it runs on (a GPU, or the
CPU): mixed precision against float32, exact resume, and DDP over two GPUs where there are
two. It trains small models on a small synthetic root and writes ``gpu_check.json`` and
``gpu_check.md`` into ``--out``.

    python -m pipelines.gpu_check --out runs/gpu_check              # auto: CUDA when present
    python -m pipelines.gpu_check --out runs/gpu_check --device cpu  # the same on the CPU
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import click

from mmflow_data.files import OutputFolder, atomic_write
from mmflow_data.markdown import table

#: The synthetic root: train sequences and frames of each (small, so a check takes minutes).
CHECK_SEQUENCES, CHECK_FRAMES = 6, 24
#: Validation pairs each precision is scored on (the held-out split).
CHECK_VAL_PAIRS = 60


def make_root(out: Path, seed: int) -> Path:
    """A synthetic root prepared into shards, with a 'val' split of held-out sequences."""
    # deferred: the data side's imports (scipy, h5py), only where a check runs
    from mmflow_data.prepare import PrepareConfig, prepare
    from mmflow_data.synth import SynthConfig, synthesize

    raw, shards = out / "raw", out / "shards"
    if (shards / "index.json").exists():
        return shards
    synthesize(
        raw,
        SynthConfig(train_sequences=CHECK_SEQUENCES, test_sequences=2, frames=CHECK_FRAMES, seed=seed),
        progress=False,
    )
    split = {f"train/sequence_{i}": "train" for i in range(CHECK_SEQUENCES)}
    split.update({f"test/lab1/sequence_{i}": "val" for i in range(2)})
    (out / "split.json").write_text(json.dumps(split))
    prepare(raw, shards, PrepareConfig(split=str(out / "split.json")), progress=False)
    return shards


def precision_rows(shards: Path, runs: Path, config: str, epochs: int, device: str) -> list[dict]:
    """Validation EPE3D of the same run in float32 and each mixed precision the device has."""
    # deferred: torch (4.3 s to import) only where a check runs
    import torch

    from diff_model.config import CONFIGS, RunOptions
    from diff_model.training.loop import train

    cfg = replace(CONFIGS[config], epochs=epochs, val_split="val", val_max_samples=CHECK_VAL_PAIRS)
    amps = ["off", "bf16"] + (["fp16"] if device.startswith("cuda") or torch.cuda.is_available() else [])
    rows = []
    for amp in amps:
        run = runs / f"amp_{amp}"
        last = train(shards, cfg, run, RunOptions(device=device, amp=amp, progress=False), overwrite=True)
        rows.append({"amp": amp, "val_epe3d_mm": last["val_epe3d_mm"], "samples_per_s": last["samples_per_s"]})
    for r in rows:
        r["ratio_to_fp32"] = r["val_epe3d_mm"] / rows[0]["val_epe3d_mm"]
    return rows


def resume_rows(shards: Path, runs: Path, config: str, device: str) -> list[dict]:
    """Two epochs straight against one, then a resume for the second: the largest weight
    difference, with and without ``--deterministic``."""
    # deferred: torch (4.3 s to import) only where a check runs
    import torch

    from diff_model.config import CONFIGS, RunOptions
    from diff_model.training.loop import train

    cfg = replace(CONFIGS[config], epochs=2)
    rows = []
    for deterministic in (False, True):
        opts = RunOptions(device=device, progress=False, deterministic=deterministic)
        tag = "deterministic" if deterministic else "default"
        train(shards, cfg, runs / f"straight_{tag}", opts, overwrite=True)
        train(shards, cfg, runs / f"resumed_{tag}", opts, overwrite=True, stop_after_epoch=1)
        train(shards, cfg, runs / f"resumed_{tag}", opts, resume=True)
        a, b = (
            torch.load(runs / f"{k}_{tag}" / "checkpoint.pt", weights_only=True)["model"]
            for k in ("straight", "resumed")
        )
        diff = max(float((a[k].double() - b[k].double()).abs().max()) for k in a)
        rows.append({"deterministic": deterministic, "max_weight_difference": diff, "exact": diff == 0.0})
    return rows


def ddp_row(shards: Path, runs: Path, config: str) -> dict:
    """One epoch under torchrun on two GPUs: its exit status and the ranks' weight spread;
    skipped with fewer than two GPUs."""
    # deferred: torch (4.3 s to import) only where a check runs
    import torch

    if torch.cuda.device_count() < 2:
        return {"skipped": f"{torch.cuda.device_count()} GPU(s) here; DDP needs 2"}
    run = runs / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "-m", "diff_model.cli", "train"]
    cmd += ["--shards", str(shards), "--config", config, "--out", str(run), "--epochs", "1", "--overwrite"]
    r = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    if r.returncode != 0:
        return {"exit_status": r.returncode, "error": (r.stderr.strip().splitlines() or [""])[-1][:300]}
    last = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
    return {"exit_status": 0, "world_size": last["world_size"], "ranks_weight_spread": last["ranks_weight_spread"]}


def render(result: dict) -> str:
    """gpu_check.md from gpu_check.json's content."""
    lines = [f"# Training-path check on {result['device_name']}", "", f"Config `{result['config']}`.", ""]
    lines += table(
        ["precision", "val EPE3D (mm)", "÷ float32", "samples/s"],
        [
            [r["amp"], f"{r['val_epe3d_mm']:.3f}", f"{r['ratio_to_fp32']:.3f}", f"{r['samples_per_s']:.1f}"]
            for r in result["precision"]
        ],
    )
    lines += [""] + table(
        ["resume", "largest weight difference", "exact"],
        [
            [
                "--deterministic" if r["deterministic"] else "default",
                f"{r['max_weight_difference']:.3g}",
                str(r["exact"]),
            ]
            for r in result["resume"]
        ],
    )
    lines += ["", f"DDP over 2 GPUs: {json.dumps(result['ddp'])}"]
    return "\n".join(lines) + "\n"


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Folder of the check's data and results.")
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda or cuda:N.")
@click.option("--config", default="tiny", show_default=True, help="The config every run trains.")
@click.option(
    "--epochs", type=click.IntRange(min=1), default=4, show_default=True, help="Epochs of each precision run."
)
@click.option("--seed", type=int, default=0, show_default=True)
def main(out: Path, device: str, config: str, epochs: int, seed: int) -> None:
    """Mixed precision against float32, exact resume and DDP, on this machine."""
    # deferred: torch (4.3 s to import) only where a check runs
    import torch

    from diff_model.training.distributed import resolve_device

    dev = resolve_device(device)
    with OutputFolder(out, command="pipelines.gpu_check") as folder:
        shards, runs = make_root(folder.out_dir, seed), folder.out_dir / "runs"
        result = {
            "device": str(dev),
            "device_name": torch.cuda.get_device_name(dev)
            if dev.type == "cuda"
            else f"cpu ({torch.get_num_threads()} threads)",
            "torch": torch.__version__,
            "config": config,
            "precision": precision_rows(shards, runs, config, epochs, str(dev)),
            "resume": resume_rows(shards, runs, config, str(dev)),
            "ddp": ddp_row(shards, runs, config) if dev.type == "cuda" else {"skipped": "not on CUDA"},
        }
        atomic_write(folder.path("gpu_check.json"), json.dumps(result, indent=2) + "\n")
        atomic_write(folder.path("gpu_check.md"), render(result))
    click.echo(render(result))


if __name__ == "__main__":
    main()
