"""The ``diff-model`` command line (named so that it never shadows the system ``diff``).
Expected errors end with one line and exit status 2 (``mmflow_data.errors``)."""

from __future__ import annotations

import os
from dataclasses import fields
from pathlib import Path

import click
import numpy as np

from diff_model.config import (
    ACTIVATIONS,
    AMP_CHOICES,
    CENTRINGS,
    CONDITIONINGS,
    CONFIGS,
    MAX_STEPS,
    ORACLE_PRIORS,
    PRIORS,
    RunOptions,
    TrainConfig,
    load_config,
)
from diff_model.data.clouds import MAX_EVAL_POINTS
from diff_model.data.pairs import data_frame_rate, open_split
from diff_model.evaluation.evaluate import evaluate as evaluate_predictions
from diff_model.evaluation.evaluate import write_report
from diff_model.evaluation.metrics import confidence_table
from diff_model.evaluation.uncertainty import reliability_plot
from diff_model.predict.baselines import UNTRAINED
from diff_model.predict.methods import predictor_for
from diff_model.predict.spread import spread_radius
from diff_model.predict.stream import FilePredictor, pairs_to_predict, predict_pairs, prediction_info
from diff_model.training.checkpoint import model_from_checkpoint
from diff_model.training.distributed import resolve_device
from diff_model.training.loop import train as train_run
from diff_model.training.stop_options import stop_rule_options
from mmflow_data.errors import FiniteFloatRange, GuardedGroup, UserError, debug_option
from mmflow_data.files import OutputFile, atomic_write, check_output_file, real, refuse_overlap
from mmflow_data.predictions import Predictions, write_predictions
from mmflow_data.shards import ShardDataset, shard_inputs, shard_root

DEVICE_HELP = "auto (CUDA when available), cpu, cuda, cuda:N or mps."
#: ``--device`` of train, eval and predict.
device_option = click.option("--device", default=RunOptions.device, show_default=True, help=DEVICE_HELP)
#: The most starts --samples takes: each is a full ODE run of the pair (the encoder once).
MAX_SAMPLES = 256
#: ``--steps`` of eval and predict: Euler steps of the ODE.
steps_option = click.option(
    "--steps",
    type=click.IntRange(min=1, max=MAX_STEPS),
    default=TrainConfig.steps,
    show_default=True,
    help="Euler steps of the ODE.",
)


@click.group(cls=GuardedGroup, context_settings={"help_option_names": ["-h", "--help"]})
@debug_option
def main():
    """diff-model: train and evaluate DiFF (Doppler-informed flow matching) on mmflow shards."""


@main.command()
@click.option(
    "--shards",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    required=True,
    help="Shard folder from 'mmflow prepare'.",
)
@click.option("--config", "config", default="cpu", show_default=True, help=f"{' | '.join(CONFIGS)} | a JSON file.")
@click.option(
    "--out", "out", type=click.Path(path_type=Path), required=True, help="Run folder (checkpoint, metrics log)."
)
@click.option("--resume", is_flag=True, help="Continue RUN/checkpoint.pt exactly; with --epochs, extend it.")
@click.option("--overwrite", is_flag=True, help="Start again in a run folder that already holds a checkpoint.")
@click.option("--epochs", type=click.IntRange(min=1), default=None, help="Override the config's epochs.")
@click.option("--prior", type=click.Choice(PRIORS), default=None, help="Training prior.")
@click.option(
    "--activation",
    "model_activation",
    type=click.Choice(ACTIVATIONS),
    default=None,
    help="Ablation: KAN or MLP layers.",
)
@click.option(
    "--conditioning", "model_conditioning", type=click.Choice(CONDITIONINGS), default=None, help="Ablation: c_t or c_0."
)
@click.option(
    "--centring",
    "model_centring",
    type=click.Choice(CENTRINGS),
    default=None,
    help="Encoder centring: source (the paper's: both clouds on PC1's mean) or frame (each on its own mean).",
)
@click.option(
    "--run-batches/--shuffled-pairs",
    "run_batches",
    default=None,
    help="Batches of consecutive pairs of a sequence, each shared frame encoded once "
    "(diff and diff-t; see TrainConfig.run_batches). Default: the config's.",
)
@click.option("--seed", type=int, default=None, help="Override the config's seed.")
@click.option("--num-workers", type=click.IntRange(min=0), default=None, help="Data loader worker processes.")
@click.option(
    "--val-split",
    default=None,
    help="Log validation EPE3D/Acc3D on this split after every epoch "
    "(a held-out split; reported only, never used to select).",
)
@stop_rule_options()
@device_option
@click.option(
    "--amp",
    type=click.Choice(AMP_CHOICES),
    default=RunOptions.amp,
    show_default=True,
    help="Mixed precision: bf16 (CPU or CUDA) or fp16 (CUDA, with loss scaling).",
)
@click.option("--compile", "compile_decoder", is_flag=True, help="torch.compile the decoder (the part run per step).")
@click.option(
    "--tensorboard/--no-tensorboard",
    default=RunOptions.tensorboard,
    show_default=True,
    help="Write TensorBoard event files of the run (the numbers of metrics.jsonl); watch with "
    "'tensorboard --logdir RUN' (or the folder above several runs).",
)
@click.option(
    "--deterministic",
    is_flag=True,
    help="torch's deterministic algorithms: a CUDA resume then repeats an uninterrupted run exactly "
    "(the CPU's already does).",
)
@click.option(
    "--log-dir",
    type=click.Path(path_type=Path),
    default=None,
    help="Folder of the TensorBoard event files (default: RUN/tb).",
)
def train(shards, config, out, resume, overwrite, **options):
    """Train DiFF on the train split of SHARDS. Under torchrun it trains data parallel."""

    run = {f.name: options.pop(f.name) for f in fields(RunOptions) if f.name in options}
    inputs = shard_inputs(shards) + ([Path(config)] if Path(config).is_file() else [])
    for output in [out] + ([run["log_dir"]] if run["log_dir"] is not None and run["tensorboard"] else []):
        refuse_overlap(real(output), [real(p) for p in inputs])
    cfg = load_config(config, **options)  # the config fields the options name; None keeps the config's
    run["log_dir"] = None if run["log_dir"] is None else str(run["log_dir"])
    options = RunOptions(**run)
    last = train_run(shards, cfg, out, options, resume=resume, overwrite=overwrite)
    if int(os.environ.get("RANK", "0")) != 0:
        return  # under torchrun rank 0 alone reports
    if not last.get("epochs_run"):
        click.echo(
            f"already trained to epoch {last.get('epoch')} of {cfg.epochs}; nothing to do "
            "(pass a larger --epochs with --resume to extend it)"
        )
        return
    click.echo(f"trained to epoch {last['epoch']}: loss {last['loss']:.4e}; checkpoint {out / 'checkpoint.pt'}")


#: eval's options that a predictions file fixes when it is made: option -> its info field.
FILE_FIXED_OPTIONS = {"steps": "steps", "prior": "prior", "samples": "samples"}


def options_of_file(pred: Predictions, scoring: dict, ctx: click.Context) -> dict:
    """The steps, prior and samples a predictions file was made with, as eval's options;
    UserError naming the option where one given on the command line contradicts it (a
    file's flow cannot be scored as another run's)."""
    out = {}
    for option, field in FILE_FIXED_OPTIONS.items():
        held = getattr(pred.info, field)
        given = ctx.get_parameter_source(option) == click.core.ParameterSource.COMMANDLINE
        if given and scoring[option] != held and held not in ("", 0):
            raise UserError(
                f"--{option} {scoring[option]}: {pred.path} was predicted with {option} {held}; "
                f"leave --{option} out (eval takes it from the file) or predict again"
            )
        out[option] = held if held not in ("", 0) else scoring[option]
    return out


@main.command("eval")
@click.option("--shards", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True)
@click.option("--ckpt", type=click.Path(path_type=Path), default=None, help="A checkpoint.pt from 'diff-model train'.")
@click.option(
    "--predictions",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help="Score a predictions file from 'diff-model predict' on these shards instead of a checkpoint.",
)
@steps_option
@click.option(
    "--prior",
    type=click.Choice(PRIORS),
    default=TrainConfig.eval_prior,
    show_default=True,
    help="Test-time prior; radial_gt is an oracle (derived from the ground truth) and is labelled so.",
)
@click.option("--split", default="test", show_default=True)
@click.option("--baselines", default="zero,doppler,nearest", show_default=True, help="Comma-separated, or ''.")
@click.option(
    "--out", type=click.Path(path_type=Path), default=None, help="Report folder (default: beside the checkpoint)."
)
@device_option
@click.option(
    "--samples",
    type=click.IntRange(min=1, max=MAX_SAMPLES),
    default=1,
    show_default=True,
    help="DiFF only: the mean of this many flows from noisy starts, with their spread's calibration "
    "(coverage against the nominal, AUROC for Acc3D Strict failures) in metrics.json.",
)
@click.option(
    "--spread-scale",
    type=FiniteFloatRange(min=0.0, min_open=True),
    default=1.0,
    show_default=True,
    help="Multiply the spread by this before scoring its calibration: fit it on validation subjects "
    "(the median_calibration_factor of an eval on --split val), never on the test subjects.",
)
@click.option(
    "--gt-confidence",
    is_flag=True,
    help="Also score, pooled over returns, those with trusted ground truth (gt_error_bound_m at most 2 mm) "
    "and those whose label may be another part's (label_margin_m below 2 cm) apart from the rest; the "
    "plain metrics stay the headline.",
)
def evaluate(shards, ckpt, predictions, split, baselines, out, gt_confidence, **scoring):
    """Evaluate a checkpoint, or a predictions file (and baselines): metrics.json and a
    Table II-style table.md. ``scoring``: the device, and steps, prior, samples and
    spread_scale as ``predictor_for`` takes them (a predictions file keeps the steps and
    prior it was made with)."""
    device = scoring.pop("device")

    if (ckpt is None) == (predictions is None):
        raise UserError("diff-model eval: give exactly one of --ckpt and --predictions")
    source = Path(ckpt or predictions)
    out = Path(out or source.parent / "eval")
    refuse_overlap(real(out), [real(p) for p in [source, *shard_inputs(shards)]])
    if predictions is not None:
        d = FilePredictor(Predictions(predictions), scoring["spread_scale"])
        d.predictions.check_against(Path(shards), open_split(shards, split).samples)
        scoring.update(options_of_file(d.predictions, scoring, click.get_current_context()))
    else:
        dev = resolve_device(device)
        model, cfg = model_from_checkpoint(ckpt, device=dev)
        d = predictor_for(model, cfg, device=dev, fps_hz=data_frame_rate(shards), **scoring)
    preds = {d.name: d}
    names = [b for b in baselines.split(",") if b]
    if "doppler" in names and not ShardDataset(shards).has_doppler:
        click.echo("note: these shards carry no Doppler measurement; the 'doppler' baseline is left out")
        names.remove("doppler")
    for b in names:
        if b not in UNTRAINED:
            raise UserError(f"--baselines: unknown baseline '{b}' (known: {', '.join(UNTRAINED)})")
        preds[b] = UNTRAINED[b]()
    res = evaluate_predictions(preds, shards, split, gt_confidence=gt_confidence)
    cut = next(iter(res.values()))["aggregate"]["pairs_subsampled"]
    if cut:
        click.echo(
            f"note: {cut} pair(s) had a cloud of more than {MAX_EVAL_POINTS} points; each was cut to that many "
            "rows drawn by numpy.random.default_rng([K, cloud]), the same rows for every method"
        )
    prior = scoring["prior"]
    title = f"{split} split, {scoring['steps']} steps, prior {prior}"
    if prior in ORACLE_PRIORS:
        title += f" — {ORACLE_PRIORS[prior]}"
    mpath, tpath = write_report(res, out, title=title)
    click.echo(tpath.read_text())
    if gt_confidence:
        click.echo("By the ground truth's confidence (pooled over returns):\n")
        click.echo(confidence_table({n: r["aggregate"] for n, r in res.items()}) + "\n")
    spread_info = res[d.name]["aggregate"].get("uncertainty")
    if spread_info:
        click.echo(spread_sentence(spread_info))

        png = reliability_plot(
            {f"{d.name}, spread x {scoring['spread_scale']:g}": spread_info["reliability"]},
            out / "reliability.png",
            f"observed coverage, {split} split",
        )
        click.echo(f"reliability plot: {png}")
    click.echo(f"wrote {mpath} and {tpath}")


@main.command()
@click.option("--ckpt", type=click.Path(path_type=Path), required=True)
@click.argument("shards", type=click.Path(exists=True, path_type=Path))
@click.option(
    "--frame",
    "k",
    type=click.IntRange(min=0),
    default=None,
    help="Only the pair (K, K+1) of the shard file SHARDS, written as an (N, 3) .npy. Without it, every pair.",
)
@click.option("--split", default=None, help="With a shard folder: only this split (default: every split).")
@steps_option
@click.option("--prior", type=click.Choice(PRIORS), default=TrainConfig.eval_prior, show_default=True)
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    default=None,
    help="Output: a predictions .h5 (default: predictions.h5), or with --frame a .npy (default: pred_<K>.npy).",
)
@click.option(
    "--samples",
    type=click.IntRange(min=1, max=MAX_SAMPLES),
    default=1,
    show_default=True,
    help="DiFF only: the mean of this many flows from noisy starts, and their per-axis standard deviation "
    "(in the predictions file, or with --frame in OUT_spread.npy, (N, 4) with its radius), in metres.",
)
@device_option
@click.option("--overwrite", is_flag=True, help="Replace an existing predictions file.")
def predict(ckpt, shards, k, split, out, overwrite, **sampling):
    """Predict the flow of every pair of SHARDS (a shard folder, or one shard file of it)
    into one predictions file, sequence by sequence in frame order; a causal DiFF-T
    predicts online, each frame encoded once. ``diff-model eval --predictions`` scores it,
    ``mmflow view --predictions`` shows it. ``sampling``: steps, prior, samples, device."""
    steps, prior, samples, device = (sampling[name] for name in ("steps", "prior", "samples", "device"))

    root = shards if shards.is_dir() else shard_root(shards)
    if root is None:
        raise UserError(f"{shards}: not inside a shard folder with index.json")
    if k is not None:
        if shards.is_dir():
            raise UserError(f"--frame {k}: give one shard file, not the folder {shards}")
        return _predict_one_pair(ckpt, shards, root, k, steps, prior, out, samples, resolve_device(device))
    only = None if shards.is_dir() else str(real(shards).relative_to(real(root)))
    inputs = [ckpt, shards, *shard_inputs(root, None if only is None else [only])]
    out = check_output_file(out or Path("predictions.h5"), inputs, (".h5",), "--out")
    with OutputFile(out, command="diff-model predict"):
        if out.exists() and not overwrite:
            raise UserError(f"{out}: already exists; pass --overwrite to replace it")
        dev = resolve_device(device)
        model, cfg = model_from_checkpoint(ckpt, device=dev)
        pred = predictor_for(model, cfg, prior, steps, device=dev, samples=samples, fps_hz=data_frame_rate(root))
        ds = pairs_to_predict(root, split, only, getattr(pred, "window_offsets", ()))
        files, pairs = predict_pairs(pred, ds)
        write_predictions(out, prediction_info(pred, cfg, ckpt, split, root), files, pairs)
    points = sum(len(p.row) for p in pairs)
    click.echo(f"wrote {out}: {len(pairs)} pairs of {len(files)} sequences ({points} points), method {pred.name}")
    partial_window_note(pred, pairs)


def partial_window_note(pred, pairs) -> None:
    """One line on the pairs a temporal model predicted with fewer past frames than its
    window has (a recording's first frames, or gaps): which, per sequence."""
    full = sum(1 for o in getattr(pred, "window_offsets", ()) if o < 0)
    short: dict[str, list[int]] = {}
    for p in pairs:
        if p.past_frames is not None and p.past_frames < full:
            short.setdefault(p.sequence, []).append(p.k)
    if short:
        where = "; ".join(f"{seq}: K = {', '.join(map(str, ks))}" for seq, ks in sorted(short.items()))
        click.echo(
            f"note: {sum(map(len, short.values()))} of {len(pairs)} pairs were predicted with a partial window "
            f"(fewer than its {full} past frames; 'eval' scores them by past frames): {where}"
        )


def _predict_one_pair(ckpt, shard, root, k, steps, prior, out, samples, dev):
    """``predict --frame K``: one pair of one shard file, as an (N, 3) .npy in metres, on ``dev``."""
    rel = str(real(shard).relative_to(real(root)))
    inputs = [ckpt, shard, *shard_inputs(root, [rel])]
    out = check_output_file(out or Path(f"pred_{k}.npy"), inputs, (".npy",), "--out")
    model, cfg = model_from_checkpoint(ckpt, device=dev)
    ds = ShardDataset(root, window_offsets=cfg.model.window_offsets)  # a temporal model's window comes with the pair
    idx = next((i for i, s in enumerate(ds.samples) if s["file"] == rel and s["k"] == k), None)
    if idx is None:
        raise UserError(f"{shard}: no pair ({k}, {k + 1}) in this shard")
    sample = ds[idx]
    if len(sample["pc1"]) == 0 or len(sample["pc2"]) == 0:
        raise UserError(
            f"{shard}: pair ({k}, {k + 1}) has an empty crop ({len(sample['pc1'])} and "
            f"{len(sample['pc2'])} points): nothing to predict"
        )
    pred = predictor_for(model, cfg, prior, steps, device=dev, samples=samples, fps_hz=data_frame_rate(root))
    flow, std = pred.predict_spread(sample) if samples > 1 else (pred.predict(sample), None)
    spread_out = out.with_name(out.stem + "_spread.npy")
    if std is not None:
        check_output_file(spread_out, inputs, (".npy",), "--out")
    for path, values in (
        (out, flow),
        (spread_out, None if std is None else np.concatenate([std, spread_radius(std)[:, None]], axis=1)),
    ):
        if values is not None:
            atomic_write(path, lambda tmp, v=values: _save_npy(tmp, v))
    click.echo(
        f"wrote {out} ({len(flow)} points); mean |flow| {np.linalg.norm(flow, axis=1).mean() * 1000:.1f} mm"
        + (f"; spread in {spread_out}" if std is not None else "")
    )


def _save_npy(tmp: Path, values: np.ndarray) -> None:
    with open(tmp, "wb") as f:
        np.save(f, values.astype(np.float32))


def spread_sentence(u: dict) -> str:
    """One line on a spread's calibration (``uncertainty.uncertainty_summary``)."""
    c1, c2 = u["coverage"]["1sigma"], u["coverage"]["2sigma"]
    auroc = "n/a" if u["auroc_strict_failure"] is None else f"{u['auroc_strict_failure']:.2f}"
    return (
        f"spread: median radius {u['radius_median_mm']:.2f} mm (x{u['scale']:g}); truth within 1 sigma "
        f"{c1['observed'] * 100:.1f} % (nominal {c1['nominal'] * 100:.1f} %), within 2 sigma "
        f"{c2['observed'] * 100:.1f} % (nominal {c2['nominal'] * 100:.1f} %); AUROC for the "
        f"{u['strict_failures']} Acc3D Strict failures {auroc}; median calibration factor "
        f"{u['median_calibration_factor']:.2f}"
        if u["median_calibration_factor"]
        else "spread: all zero"
    )


if __name__ == "__main__":
    main()
