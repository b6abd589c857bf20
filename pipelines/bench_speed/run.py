"""Speed benchmark: every hot path timed side by side with what it is compared against.

    python -m pipelines.bench_speed --out pipelines/results

Each row: what was timed, the median of several runs after a warm-up, the comparison and
the ratio. Timings belong here, never in the test suite.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from mmflow_data.errors import GuardedCommand
from pipelines.bench_speed.cpu import (
    bench_inference,
    bench_inference_fresh_process,
    bench_knn,
    bench_neighbour_block,
    bench_rational,
    peak_memory_unfused,
)
from pipelines.bench_speed.data import bench_data
from pipelines.bench_speed.gpu import run_gpu_suite
from pipelines.bench_speed.harness import kernels, pin_process
from pipelines.bench_speed.render import write_table
from pipelines.bench_speed.temporal import bench_online, bench_temporal
from pipelines.bench_speed.training import bench_compile, bench_run_batches, bench_training, profile_training
from pipelines.bench_speed.viewer import bench_viewer
from pipelines.measure import machine_info


@click.command(cls=GuardedCommand, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--out", type=click.Path(path_type=Path), default=Path("runs/speed"), show_default=True)
@click.option("--repeats", default=5, show_default=True)
@click.option(
    "--rows", "rational_rows", default=16 * 512 * 24, show_default=True, help="Rows of the rational benchmark."
)
@click.option("--sizes", default="128,512,1024,4096", show_default=True, help="Inference point counts.")
@click.option("--skip-data", is_flag=True, help="Skip the data-side rows.")
@click.option("--quick", is_flag=True, help="Small sizes (a smoke run, not a measurement).")
@click.option(
    "--device",
    default="cpu",
    show_default=True,
    help="cpu: every CPU row (speed.md); cuda or cuda:N: the GPU suite (speed_gpu.md): inference against "
    "FLOT, training samples/s (float32, bf16, --compile), peak memory at N=4096, a 2-process DDP run.",
)
def main(out, repeats, rational_rows, sizes, skip_data, quick, device):
    """Time the hot paths and write OUT/speed.md and speed.json (speed_gpu.* with --device cuda)."""

    command = "python -m pipelines.bench_speed " + " ".join(sys.argv[1:])
    pinned = pin_process()
    info = machine_info() | {
        "pinned": f"{pinned['threads']} threads, "
        + (
            f"glibc mmap threshold {pinned['mmap_threshold_bytes']} bytes and trim threshold "
            f"{pinned['trim_threshold_bytes']} bytes (the prepare rows keep glibc's own policy, as the CLI does)"
            if pinned["mmap_threshold_bytes"]
            else "allocator not pinned (not glibc)"
        )
    }
    if device != "cpu":
        md = write_table(run_gpu_suite(device, repeats), info, Path(out), command, stem="speed_gpu")
        click.echo(md.read_text())
        return
    if quick:
        repeats, rational_rows, sizes = 2, 4096, "64,128"
    rows = bench_rational(rational_rows, repeats)
    rows += bench_neighbour_block(repeats, *((2, 64, 8, 16) if quick else ()))
    with kernels("auto"):  # the default kernels, whatever the caller's environment says
        ns = [int(s) for s in sizes.split(",")]
        rows += bench_inference(ns, repeats)
        rows += bench_inference_fresh_process(512 if 512 in ns else ns[0], repeats)
        rows += bench_training(max(2, repeats // 2), *((64, 2) if quick else (512, 16)))
        rows += bench_run_batches(
            max(2, repeats // 2), (("tiny", 64, 2),) if quick else (("cpu", 256, 8), ("paper", 512, 16))
        )
        rows += bench_temporal(max(2, repeats // 2), *((64, 2, "tiny") if quick else (512, 16, "paper")))
        rows += bench_online(repeats, *((64, "tiny", 12) if quick else (512, "paper")))
        if not quick:
            rows += bench_compile()
    rows += peak_memory_unfused(512 if quick else 4096)
    rows += bench_knn(512 if quick else 4096, repeats)
    if not skip_data:
        rows += bench_data(1, 8, 2) if quick else bench_data(3)
        rows += bench_viewer(2 if quick else 5, 8 if quick else 60)
    with kernels("auto"):
        profile = profile_training(repeats, (("tiny", 64, 2),) if quick else (("cpu", 256, 8), ("paper", 512, 16)))
    md = write_table(rows, info, Path(out), command, profile=profile)
    click.echo(md.read_text())
