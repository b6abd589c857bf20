"""The paper recipe on a real mmBody download: RAW_ROOT -> prepare --split paper ->
training with the 'paper' config -> evaluation on the test split -> report. Every step
resumes after an interruption (complete shards are kept, training continues from its
last epoch checkpoint, a finished training is not redone).

    python -m pipelines.mmbody /data/mmBody --out runs/mmbody
"""
from __future__ import annotations

import json
from pathlib import Path

import click

from diff_model.config import RunOptions, load_config
from diff_model.metrics import table_ii
from mmflow_data.errors import GuardedCommand
from mmflow_data.files import atomic_write
from mmflow_data.prepare import PrepareConfig, prepare

from .report_blocks import cumulative_epe_plot, machine_info, write_json


@click.command(cls=GuardedCommand, context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("raw_root", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), default=Path("runs/mmbody"), show_default=True)
@click.option("--config", default="paper", show_default=True, help="Training config: paper | cpu | tiny | JSON file.")
@click.option("--split", default="paper", show_default=True, help="Shard split: paper | all | JSON file.")
@click.option("--epochs", type=int, default=None, help="Override the config's epochs.")
@click.option("--workers", default=1, show_default=True, help="Parallel prepare workers.")
@click.option("--fps", default=30.0, show_default=True, help="C of the measured Doppler prior.")
@click.option("--doppler-sign", type=click.Choice(["1", "-1"]), default="1", show_default=True,
              help="sigma of the measured prior; check it first with 'mmflow doppler-check RAW_ROOT'.")
@click.option("--steps", default=10, show_default=True, help="ODE steps at evaluation.")
@click.option("--device", default=None)
@click.option("--quiet", is_flag=True)
def main(raw_root, out, config, split, epochs, workers, fps, doppler_sign, steps, device, quiet):
    """Run the paper's mmBody protocol on RAW_ROOT (resumable)."""
    report = run_mmbody(raw_root, out, config, split, epochs, workers, fps, float(doppler_sign), steps, device,
                        progress=not quiet)
    click.echo(f"report: {report}")


def run_mmbody(raw_root: Path, out: Path, config: str = "paper", split: str = "paper", epochs: int | None = None,
               workers: int = 1, fps: float = 30.0, doppler_sign: float = 1.0, steps: int = 10,
               device: str | None = None, progress: bool = True) -> Path:
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.baselines import UNTRAINED
    from diff_model.evaluate import DiFFPredictor, evaluate, write_report
    from diff_model.train import CHECKPOINT, model_from_checkpoint, resolve_device, train_unless_finished


    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shards, run = out / "shards", out / "run"
    click.echo("[mmbody] prepare shards (complete shards from an earlier run are kept)")
    prep = prepare(raw_root, shards, PrepareConfig(fps=fps, doppler_sign=doppler_sign, split=split),
                   workers=workers, progress=progress)
    cfg = load_config(config, epochs=epochs)
    ck = run / CHECKPOINT
    if train_unless_finished(shards, cfg, run, f"train DiFF, '{cfg.name}' config",
                             RunOptions(device=device, progress=progress)) is None:
        click.echo(f"[mmbody] training already finished ({ck})")
    click.echo("[mmbody] evaluate on the test split (measured Doppler prior)")
    dev = resolve_device(device)
    model, cfg = model_from_checkpoint(ck, device=dev)
    preds = {"DiFF": DiFFPredictor(model, cfg, "doppler", steps, dev), **{k: c() for k, c in UNTRAINED.items()}}
    results = evaluate(preds, shards, "test", progress=progress)
    write_report(results, out / "eval", title=f"mmBody test split, {steps} steps")
    cum = cumulative_epe_plot(results, out / "cumulative_epe.png", "mmBody test split")
    info = machine_info()
    aggregates = {k: v["aggregate"] for k, v in results.items()}
    write_json(out / "results.json", {"machine": info, "config": cfg.to_dict(), "methods": aggregates,
                                      "prepare": {"splits": prep["splits"], "pairs_written": prep["pairs_written"]}})
    report = atomic_write(out / "report.md", "\n".join([
        "# DiFF on mmBody (paper protocol)", "",
        f"Raw root `{raw_root}`, split `{split}` ({json.dumps(prep['splits'])} samples), config `{cfg.name}`; "
        f"test-time prior: measured Doppler (C = {fps:g}, sign {doppler_sign:+g}). Device: {info['device']}.", "",
        table_ii(aggregates, "Table II layout"), "", f"![cumulative EPE3D]({cum.name})", ""]) + "\n")
    return report


if __name__ == "__main__":
    main()
