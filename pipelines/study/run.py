"""The model study: what holds DiFF back against its own Doppler prior. Each factor is
changed one at a time against the default ('cpu' config), with several seeds, on
synthetic mmBody with a validation split of unseen subjects; every run logs validation
EPE3D after each epoch beside the Doppler prior's on the same pairs.

    python -m pipelines.study --out runs/study --publish pipelines/results

Selection happens on the validation split only (test/lab2 subjects, the one convention
of ``mmflow_data.synth.write.VAL_SCENE``); the test split (test/lab1) is left alone.
Resumable: finished runs are kept, and results land in OUT/study.json after every run.
"""

from __future__ import annotations

import json
import shlex
import sys
import time
from dataclasses import replace
from pathlib import Path

import click
import numpy as np
import torch

from diff_model.config import RunOptions
from diff_model.data.pairs import open_split
from diff_model.evaluation.evaluate import evaluate
from diff_model.evaluation.intervals import VAL_PER_PAIR, paired_ratio_interval
from diff_model.evaluation.metrics import segmentation_accuracy
from diff_model.predict.baselines import DopplerPrior
from diff_model.predict.methods import predictor_for
from diff_model.training.checkpoint import CHECKPOINT, model_from_checkpoint
from diff_model.training.loop import train_unless_finished, validate_epoch
from mmflow_data.errors import GuardedCommand, UserError
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.synth import RadarConfig, SynthConfig, synthesize
from mmflow_data.synth.write import TEST_SCENE, VAL_SCENE, validation_splits

from ..benchmark.probes import end_time_curves
from ..measure import output_scale
from ..report_blocks import write_json
from .factors import EVAL_ONLY_FIELDS, FACTORS, TEMPORAL_FACTORS, factors_for
from .plan import PRE_CALIBRATION_RADAR, STUDY_RADARS, VAL_PAIRS, StudyData, dataset_shape, run_config, run_folder
from .render import write_study_report


def make_dataset(out: Path, name: str, data: StudyData, progress: bool) -> Path:
    """Synthesise and prepare one dataset once: train/ -> train, test/lab2 -> val,
    test/lab1 -> test (unseen subjects in both, ``validation_splits``). The validation
    scene is synthesised first, so that its subjects keep the seed keys that the committed
    study results were run on (a subject's key follows its scene's place, not its name).
    Every dataset of one study has the same validation and test subjects
    (``SynthConfig.test_frames``, seed keys apart from the train subjects'), so their
    scores compare directly."""

    shards = out / "data" / name / "shards"
    if (shards / "index.json").exists():
        return shards
    subjects, frames, ideal = dataset_shape(name, data)
    raw = out / "data" / name / "raw"
    radar = PRE_CALIBRATION_RADAR if data.radar == "pre-calibration" else {}
    scfg = SynthConfig(
        train_sequences=subjects,
        test_scenes=(VAL_SCENE, TEST_SCENE),
        test_sequences=data.val_subjects,
        frames=frames,
        test_frames=data.val_frames,
        seed=data.seed,
        radar=RadarConfig(ideal=ideal, **radar),
    )
    synthesize(raw, scfg, overwrite=True, progress=progress)
    split = out / "data" / name / "split.json"
    split.write_text(json.dumps(validation_splits(scfg)))
    prepare(raw, shards, PrepareConfig(split=str(split)), progress=progress)
    return shards


def one_run(
    out: Path, factor: str, label: str, overrides: dict, dataset: str, seed: int, data: StudyData, progress: bool
) -> dict:
    """Train (unless finished) and summarise one run from its metrics log."""
    shards = make_dataset(out, dataset, data, progress)
    if overrides and set(overrides) <= EVAL_ONLY_FIELDS:
        return reevaluated_run(out, (factor, label, overrides), dataset, seed, data)
    pairs = len(open_split(shards, "train"))
    cfg = run_config(overrides, seed, pairs, data, data.config)
    run = out / "runs" / run_folder(factor, label, seed)
    t = time.perf_counter()
    train_unless_finished(shards, cfg, run, f"{factor}: {label}, seed {seed}", RunOptions(progress=progress))
    log = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    last = log[-1]
    entry = {
        "factor": factor,
        "setting": label,
        "seed": seed,
        "dataset": dataset,
        "train_pairs": pairs,
        "epochs": cfg.epochs,
        "seconds": time.perf_counter() - t,
        "curve": [e["val_epe3d_mm"] for e in log],
        "samples_seen": [e["samples_seen"] for e in log],
    }
    return {**entry, **run_summary(last), **checkpoint_fits(run, shards)}


def reevaluated_run(out: Path, setting: tuple[str, str, dict], dataset: str, seed: int, data: StudyData) -> dict:
    """A setting that changes evaluation only (``EVAL_ONLY_FIELDS``, e.g. the ODE steps):
    the default run of the same seed, its last weights scored again with the setting's
    values on the same validation pairs, beside the Doppler prior. Its curve is that one
    point; ``trained_by`` names the run whose weights it scores."""

    factor, label, overrides = setting
    default_setting = factors_for(data.config)["default"][0][0]
    run = out / "runs" / run_folder("default", default_setting, seed)
    if not (run / CHECKPOINT).exists():
        raise UserError(f"{factor}: {label} scores the default's weights of seed {seed}, but {run} has no checkpoint")
    shards = out / "data" / dataset / "shards"
    t = time.perf_counter()
    model, cfg = model_from_checkpoint(run / CHECKPOINT)
    cfg = replace(cfg, **overrides)
    last = validate_epoch(model, cfg, shards, torch.device("cpu"))
    log = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    entry = {
        "factor": factor,
        "setting": label,
        "seed": seed,
        "dataset": dataset,
        "train_pairs": len(open_split(shards, "train")),
        "epochs": cfg.epochs,
        "seconds": time.perf_counter() - t,
        "curve": [last["val_epe3d_mm"]],
        "samples_seen": [log[-1]["samples_seen"]],
        "trained_by": run.name,
    }
    return {**entry, **run_summary(last), **checkpoint_fits(run, shards, cfg.steps)}


def checkpoint_fits(run: Path, shards: Path, steps: int | None = None) -> dict:
    """What the study scores of a run's last checkpoint besides its validation numbers,
    sampled with ``steps`` Euler steps (None: the config's): its output scale on the
    validation pairs (averaged over seeds by the report), its fit of training pairs
    (``train_fit``) and its part labels (``segmentation_fit``)."""
    return {
        "output_scale": output_scale(run, shards, "val", steps=steps)["value"],
        **train_fit(run, shards, steps=steps),
        **segmentation_fit(run, shards),
        **end_time_fit(run, shards),
    }


def end_time_fit(run: Path, shards: Path) -> dict:
    """A temporal run's validation EPE3D with its sampler stopped at each end time
    (0: its track start alone), on VAL_PAIRS evenly spaced validation pairs beside the
    Doppler prior: whether the network adds to its start, and where it stops adding; empty
    for a model without a track start."""
    model, cfg = model_from_checkpoint(run / CHECKPOINT)
    if cfg.method != "diff-t" or not cfg.model.track_gain:
        return {}
    curve = end_time_curves({"run": (model, cfg)}, shards, "val", max_samples=VAL_PAIRS)["run"]
    return {
        "val_end_times": [
            {"end_time": c["end_time"], "epe3d_mm": c["epe3d_mm"], "ratio_to_doppler": c["ratio_to_prior"]}
            for c in curve
        ]
    }


def run_summary(last: dict) -> dict:
    """A run's validation numbers from its last logged epoch (``validate_epoch``'s keys)."""
    entry = {}
    for k in ("epe3d_mm", "acc3d_strict", "acc3d_relax", "point_p95_mm", "point_p99_mm"):
        entry[f"val_{k}"] = last[f"val_{k}"]
        entry[f"doppler_{k}"] = last.get(f"val_doppler_{k}")
    entry["ratio_to_doppler"] = entry["val_epe3d_mm"] / entry["doppler_epe3d_mm"]
    entry.update(val_per_pair(last))
    return entry


def segmentation_fit(run: Path, shards: Path) -> dict:
    """A temporal run's part-label accuracy (%) on frame K of VAL_PAIRS evenly spaced
    validation pairs; empty for a model without a segmentation head."""
    model, cfg = model_from_checkpoint(run / CHECKPOINT)
    if cfg.method != "diff-t" or not cfg.model.parts:
        return {}
    pred, ds = predictor_for(model, cfg, cfg.eval_prior), open_split(shards, "val")
    samples = [ds[int(i)] for i in np.linspace(0, len(ds) - 1, min(VAL_PAIRS, len(ds))).round().astype(int)]
    seg = segmentation_accuracy(
        [pred.segment(s) for s in samples], [s["part"] for s in samples], list(ds.attrs().part_names)
    )
    return {"val_seg_accuracy": seg["accuracy"]}


def val_per_pair(last: dict) -> dict:
    """The last epoch's validation EPE3D per pair, the model's and the prior's, with the
    pairs (study.json keeps them, so that rows are compared pair by pair over the
    validation subjects); empty for a run logged before they were kept."""

    pp = last.get(VAL_PER_PAIR)
    if not pp or "doppler" not in pp:
        return {}
    model = [round(r["epe3d_mm"], 5) for r in pp["model"]]
    prior = [round(r["epe3d_mm"], 5) for r in pp["doppler"]]
    pairs = [[r["sequence"], r["k"]] for r in pp["model"]]
    return {
        "val_pairs": pairs,
        "val_epe_per_pair": model,
        "doppler_epe_per_pair": prior,
        "ratio_ci95": paired_ratio_interval(model, prior, [s for s, _ in pairs]),
    }


def train_fit(run: Path, shards: Path, steps: int | None = None) -> dict:
    """EPE3D of the run's last checkpoint and of the Doppler prior on VAL_PAIRS evenly
    spaced *training* pairs (no augmentation): with the validation ratio, it tells a
    model that cannot fit (train ratio near 1) from one that fits but does not carry
    over to unseen subjects (train ratio well below the validation ratio)."""
    model, cfg = model_from_checkpoint(run / CHECKPOINT)
    res = evaluate(
        {"model": predictor_for(model, cfg, cfg.eval_prior, steps), "doppler": DopplerPrior()},
        shards,
        "train",
        progress=False,
        max_samples=VAL_PAIRS,
        warmup=0,
        evenly_spaced=True,
    )
    model_epe, prior_epe = (res[k]["aggregate"]["epe3d_mm"] for k in ("model", "doppler"))
    return {
        "train_epe3d_mm": model_epe,
        "train_doppler_epe3d_mm": prior_epe,
        "train_ratio_to_doppler": model_epe / prior_epe,
    }


def backfill_train_fit(out: Path, runs: list[dict]) -> None:
    """Add the train-fit numbers to runs recorded before they existed (their checkpoints are kept)."""
    for r in runs:
        run = out / "runs" / run_folder(r["factor"], r["setting"], r["seed"])
        if "train_ratio_to_doppler" not in r and (run / "checkpoint.pt").exists():
            r.update(train_fit(run, out / "data" / r["dataset"] / "shards"))


def load_study(path: Path, data: StudyData) -> dict:
    """The study.json of an earlier invocation (or a new one); UserError when it was made
    with other data settings, since its runs would not compare with new ones."""

    if not path.exists():
        return {"data": data.__dict__, "runs": [], "commands": []}
    state = json.loads(path.read_text())
    for key, value in data.__dict__.items():
        if key in state["data"] and state["data"][key] != value:
            raise UserError(
                f"{path}: this study was made with {key} = {state['data'][key]!r}, not {value!r}; "
                "pass the same settings to resume it, or another --out"
            )
    state.setdefault("commands", [])
    return state


def run_study(
    out: Path,
    factors: list[str],
    seeds: int,
    data: StudyData,
    publish: Path | None,
    progress: bool,
    only: tuple[str, ...] = (),
    command: str | None = None,
) -> Path:
    """Every run of ``factors`` (resumable; with ``only``, the settings whose label holds
    one of those strings, the default always), study.json after each, then study.md.
    ``command``, the invocation, is recorded in study.json and listed in the report."""

    out.mkdir(parents=True, exist_ok=True)
    path = out / "study.json"
    state = load_study(path, data)
    done, commands = state["runs"], state["commands"]
    if command and command not in commands:
        commands.append(command)
    backfill_train_fit(out, done)

    def save() -> Path:
        write_json(path, {"data": data.__dict__, "runs": done, "commands": commands})
        return write_study_report(out, done, data, publish, commands)

    have = {(r["factor"], r["setting"], r["seed"]) for r in done}
    known = factors_for(data.config)
    for factor in factors:
        for label, overrides, dataset in known[factor]:
            if only and factor != "default" and not any(o in label for o in only):
                continue
            for seed in range(seeds):
                if (factor, label, seed) in have:
                    continue
                done.append(one_run(out, factor, label, overrides, dataset, seed, data, progress))
                save()  # results land as they come
    return save()


def invocation() -> str:
    """This process's command line as a user would type it (for the record in study.json)."""

    return "python -m pipelines.study " + " ".join(shlex.quote(a) for a in sys.argv[1:])


@click.command(cls=GuardedCommand, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--out", type=click.Path(path_type=Path), default=Path("runs/study"), show_default=True)
@click.option(
    "--factors",
    default="",
    help="Comma-separated factors to run [default: every factor "
    f"of the base config's study: two-frame {', '.join(FACTORS)}; temporal {', '.join(TEMPORAL_FACTORS)}].",
)
@click.option("--seeds", default=2, show_default=True, type=click.IntRange(min=1))
@click.option(
    "--train-subjects",
    default=StudyData.train_subjects,
    show_default=True,
    type=click.IntRange(min=1),
    help="Train subjects of the base dataset.",
)
@click.option(
    "--frames",
    default=StudyData.frames,
    show_default=True,
    type=click.IntRange(min=2),
    help="Frames per train subject of the base dataset.",
)
@click.option(
    "--budget",
    "sample_budget",
    default=StudyData.sample_budget,
    show_default=True,
    type=click.IntRange(min=1),
    help="Training samples shown per run (epochs = budget / train pairs, at least 4).",
)
@click.option(
    "--config", default=StudyData.config, show_default=True, help="Base training config (tiny for a smoke run)."
)
@click.option(
    "--publish",
    type=click.Path(path_type=Path),
    default=None,
    help="Copy study.json, study.md and the plots here after every run (e.g. pipelines/results).",
)
@click.option(
    "--radar",
    type=click.Choice(STUDY_RADARS),
    default=StudyData.radar,
    show_default=True,
    help="The synthetic radar of the study's datasets.",
)
@click.option(
    "--only",
    default="",
    help="Comma-separated label fragments: run only the settings that hold one "
    "(e.g. 'doppler,r_hat,64 subjects,ideal').",
)
@click.option("--quiet", is_flag=True)
def main(out, factors, seeds, publish, only, quiet, **data):
    """Run the study (resumable) and write OUT/study.json and study.md."""
    data = StudyData(**data)  # the base dataset's and config's options, by field name
    config = data.config
    known = factors_for(config)
    names = [f for f in factors.split(",") if f] or list(known)
    unknown = [f for f in names if f not in known]
    if unknown:
        raise click.UsageError(f"--factors: unknown {unknown} for config {config!r} (known: {', '.join(known)})")
    report = run_study(
        out,
        ["default"] + [f for f in names if f != "default"],
        seeds,
        data,
        publish,
        progress=not quiet,
        only=tuple(o for o in only.split(",") if o),
        command=invocation(),
    )
    click.echo(f"report: {report}")


if __name__ == "__main__":
    main()
