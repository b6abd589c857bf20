"""The ``diff-model`` command line (named so that it never shadows the system ``diff``)."""
from __future__ import annotations

import sys
from pathlib import Path

import click
import numpy as np


def _fail(msg: str) -> None:
    click.echo(f"error: {msg}", err=True)
    sys.exit(2)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main():
    """diff-model: train and evaluate DiFF (Doppler-informed flow matching) on mmflow shards."""


@main.command()
@click.option("--shards", type=click.Path(exists=True, path_type=Path), required=True, help="Shard folder from 'mmflow prepare'.")
@click.option("--config", "config", default="cpu", show_default=True, help="cpu | paper | tiny | a JSON file.")
@click.option("--out", "out", type=click.Path(path_type=Path), required=True, help="Run folder (checkpoint, metrics log).")
@click.option("--resume", is_flag=True, help="Continue exactly from RUN/checkpoint.pt.")
@click.option("--epochs", type=int, default=None, help="Override the config's epochs.")
@click.option("--prior", type=click.Choice(["doppler", "radial_gt", "gaussian"]), default=None, help="Training prior.")
@click.option("--activation", type=click.Choice(["kan", "mlp"]), default=None, help="Ablation: KAN or MLP layers.")
@click.option("--conditioning", type=click.Choice(["dynamic", "static"]), default=None, help="Ablation: c_t or c_0.")
@click.option("--seed", type=int, default=None, help="Override the config's seed.")
@click.option("--device", default=None, help="cpu or cuda (default: cuda when available).")
def train(shards, config, out, resume, epochs, prior, activation, conditioning, seed, device):
    """Train DiFF on the train split of SHARDS. Works under torchrun for data parallel."""
    from mmflow_data.shards import ShardError

    from .config import load_config
    from .train import train as run

    try:
        cfg = load_config(config, epochs=epochs, prior=prior, seed=seed, model_activation=activation,
                          model_conditioning=conditioning)
        last = run(shards, cfg, out, resume=resume, device=device)
    except (ValueError, ShardError) as exc:
        _fail(str(exc))
    click.echo(f"trained to epoch {last.get('epoch')}: loss {last.get('loss', float('nan')):.4e}; checkpoint {out / 'checkpoint.pt'}")


@main.command("eval")
@click.option("--shards", type=click.Path(exists=True, path_type=Path), required=True)
@click.option("--ckpt", type=click.Path(path_type=Path), required=True, help="A checkpoint.pt from 'diff-model train'.")
@click.option("--steps", type=int, default=10, show_default=True, help="Euler steps of the ODE.")
@click.option("--prior", type=click.Choice(["doppler", "radial_gt", "gaussian"]), default="doppler", show_default=True,
              help="Test-time prior; radial_gt is an oracle (derived from the ground truth) and is labelled so.")
@click.option("--split", default="test", show_default=True)
@click.option("--baselines", default="zero,doppler,nearest", show_default=True, help="Comma-separated, or ''.")
@click.option("--out", type=click.Path(path_type=Path), default=None, help="Report folder (default: beside the checkpoint).")
@click.option("--device", default=None)
def evaluate(shards, ckpt, steps, prior, split, baselines, out, device):
    """Evaluate a checkpoint (and baselines): metrics.json and a Table II-style table.md."""
    from mmflow_data.shards import ShardError

    from .baselines import UNTRAINED
    from .evaluate import evaluate as run, predictor_for, write_report
    from .train import model_from_checkpoint, pick_device

    dev = pick_device(device)
    try:
        model, cfg = model_from_checkpoint(ckpt, device=dev)
        preds = {}
        d = predictor_for(model, cfg, prior, steps, dev)
        preds[d.name] = d
        from mmflow_data.shards import ShardDataset

        names = [b for b in baselines.split(",") if b]
        if "doppler" in names and not ShardDataset(shards).has_doppler:
            click.echo("note: these shards carry no Doppler measurement; the 'doppler' baseline is left out")
            names.remove("doppler")
        for b in names:
            if b not in UNTRAINED:
                raise ValueError(f"unknown baseline '{b}' (known: {', '.join(UNTRAINED)})")
            preds[b] = UNTRAINED[b]()
        res = run(preds, shards, split)
    except (ValueError, ShardError) as exc:
        _fail(str(exc))
    from .config import ORACLE_PRIORS

    title = f"{split} split, {steps} steps, prior {prior}"
    if prior in ORACLE_PRIORS:
        title += f" — {ORACLE_PRIORS[prior]}"
    mpath, tpath = write_report(res, out or Path(ckpt).parent / "eval", title=title)
    click.echo(tpath.read_text())
    click.echo(f"wrote {mpath} and {tpath}")


@main.command()
@click.option("--ckpt", type=click.Path(path_type=Path), required=True)
@click.argument("shard", type=click.Path(exists=True, path_type=Path))
@click.option("--frame", "k", type=int, required=True, help="Frame K of the pair (K, K+1).")
@click.option("--steps", type=int, default=10, show_default=True)
@click.option("--prior", type=click.Choice(["doppler", "radial_gt", "gaussian"]), default="doppler", show_default=True)
@click.option("--out", type=click.Path(path_type=Path), default=None, help="Output .npy (default: pred_<K>.npy).")
def predict(ckpt, shard, k, steps, prior, out):
    """Predict the flow of pair (K, K+1) of one shard file; writes an (N, 3) .npy in metres."""
    from mmflow_data.shards import ShardDataset, ShardError

    from .evaluate import predictor_for
    from .train import model_from_checkpoint

    try:
        shard = Path(shard)
        root = next(p for p in [shard.parent, *shard.parents] if (p / "index.json").is_file())
        ds = ShardDataset(root)
        rel = str(shard.resolve().relative_to(root.resolve()))
        idx = next((i for i, s in enumerate(ds.samples) if s["file"] == rel and s["k"] == k), None)
        if idx is None:
            raise ValueError(f"{shard}: no pair ({k}, {k + 1}) in this shard")
        model, cfg = model_from_checkpoint(ckpt)
        flow = predictor_for(model, cfg, prior, steps).predict(ds[idx])
    except StopIteration:
        _fail(f"{shard}: not inside a shard folder with index.json")
    except (ValueError, ShardError) as exc:
        _fail(str(exc))
    out = out or Path(f"pred_{k}.npy")
    np.save(out, flow.astype(np.float32))
    click.echo(f"wrote {out} ({len(flow)} points); mean |flow| {np.linalg.norm(flow, axis=1).mean() * 1000:.1f} mm")


if __name__ == "__main__":
    main()
