"""The demo, the README's main job: synthetic mmBody -> ground truth -> shards -> DiFF
training (the 'cpu' config) -> evaluation against baselines -> report.md with plots.

    python -m pipelines.demo --out runs/demo
"""
from __future__ import annotations

import time
from pathlib import Path

import click


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--out", type=click.Path(path_type=Path), default=Path("runs/demo"), show_default=True,
              help="Everything is written under this folder.")
@click.option("--train-sequences", default=20, show_default=True, help="Synthetic train subjects.")
@click.option("--test-scenes", default="lab1,lab2", show_default=True, help="Test scenes.")
@click.option("--test-sequences", default=2, show_default=True, help="Unseen subjects per test scene.")
@click.option("--frames", default=30, show_default=True, help="Frames per sequence.")
@click.option("--epochs", default=None, type=int, help="Training epochs (default: the cpu config's).")
@click.option("--config", default="cpu", show_default=True, help="Training config: cpu | tiny | paper | JSON file.")
@click.option("--seed", default=0, show_default=True)
@click.option("--quiet", is_flag=True, help="No progress bars.")
def main(out: Path, train_sequences: int, test_scenes: str, test_sequences: int, frames: int, epochs: int | None,
         config: str, seed: int, quiet: bool):
    """Run the synthetic demo end to end and print where the report is."""
    report = run_demo(out, train_sequences, tuple(s for s in test_scenes.split(",") if s), frames, epochs,
                      config, seed, progress=not quiet, test_sequences=test_sequences)
    click.echo(f"report: {report}")


def run_demo(out: Path, train_sequences: int = 20, test_scenes=("lab1", "lab2"), frames: int = 30,
             epochs: int | None = None, config: str = "cpu", seed: int = 0, progress: bool = True,
             test_sequences: int = 1) -> Path:
    import shutil

    from diff_model.baselines import UNTRAINED
    from diff_model.config import load_config
    from diff_model.evaluate import DiFFPredictor, evaluate
    from diff_model.metrics import table_ii
    from diff_model.train import model_from_checkpoint, train
    from mmflow_data.inspect import format_part_table, part_table, plot_frame, view_raw_pair
    from mmflow_data.mmbody import MmBodyRoot
    from mmflow_data.prepare import PrepareConfig, prepare
    from mmflow_data.synth import SynthConfig, synthesize

    from .report import cumulative_epe_plot, machine_info, prediction_plot, write_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    timings = {}

    def step(name):
        timings[name] = time.perf_counter()
        click.echo(f"[demo] {name}")

    step("1/6 synthesise a small mmBody root")
    raw, shards, run = out / "raw", out / "shards", out / "run"
    syn = synthesize(raw, SynthConfig(train_sequences=train_sequences, test_scenes=test_scenes,
                                      test_sequences=test_sequences,
                                      frames=frames, seed=seed), overwrite=True, progress=progress)
    step("2/6 prepare shards")
    shutil.rmtree(shards, ignore_errors=True)  # the raw data were regenerated
    prep = prepare(raw, shards, PrepareConfig(), progress=progress)
    step("3/6 inspect one frame")
    seq = MmBodyRoot(raw).sequences[0]
    view = view_raw_pair(seq, min(10, frames - 2))
    parts_png = plot_frame(view, out / "part_transforms.png")
    table = format_part_table(part_table(view), "kinematic")
    step("4/6 train DiFF (cpu config)")
    cfg = load_config(config, epochs=epochs, seed=seed)
    shutil.rmtree(run, ignore_errors=True)
    last = train(shards, cfg, run, progress=progress)
    step("5/6 evaluate DiFF and baselines on unseen subjects")
    model, cfg = model_from_checkpoint(run / "checkpoint.pt")
    preds = {"DiFF": DiFFPredictor(model, cfg, prior="doppler")}
    preds.update({name: cls() for name, cls in UNTRAINED.items()})
    results = evaluate(preds, shards, "test", progress=progress)
    step("6/6 write the report")
    cum_png = cumulative_epe_plot(results, out / "cumulative_epe.png", "Cumulative per-sample EPE3D (test split)")
    from diff_model.data import open_split

    test = open_split(shards, "test")
    sample = test[len(test) // 2]
    pred_png = prediction_plot(sample, {n: p.predict(sample) for n, p in preds.items() if n in ("DiFF", "doppler")},
                               out / "prediction.png")
    info = machine_info()
    aggregates = {k: v["aggregate"] for k, v in results.items()}
    write_json(out / "results.json", {"machine": info, "config": cfg.to_dict(), "train": last, "methods": aggregates,
                                      "synth": syn, "prepare": {k: prep[k] for k in ("pairs_written", "splits")}})
    diff_epe = aggregates["DiFF"]["epe3d_mm"]
    best_base = min((v["epe3d_mm"], k) for k, v in aggregates.items() if k != "DiFF")
    verdict = (f"DiFF beats every baseline on EPE3D ({diff_epe:.2f} mm vs {best_base[1]} {best_base[0]:.2f} mm)."
               if diff_epe < best_base[0] else
               f"DiFF does **not** beat the best baseline here ({diff_epe:.2f} mm vs {best_base[1]} "
               f"{best_base[0]:.2f} mm): the demo trains briefly on little data; see pipelines/benchmark.py.")
    total = time.perf_counter() - t_start
    md = [
        "# mmflow demo report", "",
        f"Synthetic mmBody: {train_sequences} train subjects, {test_sequences} unseen test subject(s) in each of the "
        f"test scenes {', '.join(test_scenes)}, "
        f"{frames} frames each; {prep['splits']} samples per split. Trained with the `{cfg.name}` config for "
        f"{last.get('epoch')} epochs (final loss {last.get('loss', float('nan')):.3e}). DiFF starts from the measured "
        "Doppler prior at test time (no ground-truth information). Times are CPU milliseconds per sample on "
        f"{info['device']}, {info['processor']}.", "",
        table_ii(aggregates, "Table II layout, test split"), "", verdict, "",
        "## Cumulative EPE3D", "", f"![cumulative EPE3D]({cum_png.name})", "",
        f"## Per-part transforms of {view.sequence}, pair ({view.k}, {view.k + 1})", "",
        f"![per-part transforms]({parts_png.name})", "", "```", table, "```", "",
        "## Prediction against ground truth (one test pair)", "", f"![prediction]({pred_png.name})", "",
        f"Total time {total:.0f} s. Machine: {info['machine']}, torch {info['torch']}, commit {info['git_commit']}.",
    ]
    report = out / "report.md"
    report.write_text("\n".join(md) + "\n")
    click.echo(table_ii(aggregates))
    click.echo(verdict)
    return report


if __name__ == "__main__":
    main()
