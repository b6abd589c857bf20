"""The benchmark's scoring: every method's predictor on the test split, the temporal
models' track and oracle rows, their part labels, the ODE-steps sweep and what
results.json keeps of the per-pair errors."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from diff_model.data.pairs import open_split
from diff_model.evaluation.evaluate import evaluate
from diff_model.evaluation.intervals import method_intervals, paired_against, per_pair_columns, per_subject_table
from diff_model.evaluation.metrics import segmentation_accuracy
from diff_model.model.rigid import TwistPrior
from diff_model.predict.baselines import ORACLE_BASELINES, UNTRAINED, PartTrack
from diff_model.predict.methods import predictor_for
from diff_model.predict.predictors import DiFFPredictor, TemporalPredictor
from diff_model.predict.rows import rows_table

from .plan import EVAL_VARIANTS, RIGID_TRACK_RIDGE_M2, SEED_RUN, schedule_tag, variant_source
from .render import ABLATION_ROWS


def evaluate_new(trained: dict, shards: Path, progress: bool) -> tuple[dict, dict]:
    """The newly trained methods and the untrained baselines, which prove the pairs the
    same (``method_predictors``), on the test split; returns the results and their rows
    table (``diff_model.predict.rows.rows_table``)."""
    return scored_with_rows(method_predictors(trained), shards, progress)


def evaluate_all(trained: dict, shards: Path, progress: bool):
    """Every trained method, DiFF from the oracle radial prior (labelled so) and the
    untrained baselines on the test split; returns the results, the oracle's name and the
    rows table (``diff_model.predict.rows.rows_table``)."""
    preds = method_predictors(trained)
    model, cfg, _ = trained["DiFF"]
    oracle = with_variant(DiFFPredictor(model, cfg, prior="radial_gt"), "DiFF")  # reported apart, named an oracle
    preds[oracle.name] = oracle
    results, rows = scored_with_rows(preds, shards, progress)
    return results, oracle.name, rows


def scored_with_rows(preds: dict, shards: Path, progress: bool) -> tuple[dict, dict]:
    """``preds`` scored on the test split (against the truth too) and their rows table
    (``diff_model.predict.rows.rows_table``)."""
    results = evaluate(preds, shards, "test", progress=progress, gt_confidence=True)
    return results, rows_table({name: p.row for name, p in preds.items()})


def with_variant(predictor, variant: str):
    """``predictor`` with the benchmark variant whose run it uses in its row (``Row.variant``)."""
    predictor.row = replace(predictor.row, variant=variant)
    return predictor


def method_predictors(trained: dict) -> dict:
    """name -> predictor: every trained method (a temporal one with its track and oracle
    rows, ``temporal_predictors``) and the untrained baselines."""
    preds = {
        name: with_variant(predictor_for(model, cfg, prior), variant_source(name)[0])
        for name, (model, cfg, prior) in trained.items()
        if cfg.method != "diff-t"
    }
    preds.update(temporal_predictors(trained))
    preds.update({k: c() for k, c in UNTRAINED.items()})
    preds.update({c.name: c() for c in ORACLE_BASELINES.values()})
    return preds


def temporal_models(trained: dict) -> dict:
    """name -> (model, config) of the trained temporal variants (the eval-only ones are their sources')."""
    return {n: t[:2] for n, t in trained.items() if t[1].method == "diff-t" and n not in EVAL_VARIANTS}


def _temporal_variants(trained: dict):
    """(model, config, test-time prior, ``schedule_tag``, the variant whose run it uses) of
    each trained temporal DiFF."""
    return [(*v, schedule_tag(name), variant_source(name)[0]) for name, v in trained.items() if v[1].method == "diff-t"]


def temporal_predictors(trained: dict) -> dict:
    """For every trained temporal DiFF, named with its protocol and window: the model,
    its track start alone (predicted labels, no flow network), and the hand-built track
    on the shards' own labels, the same track with each part's rotation from the Doppler
    (the rigid part track) and the model run from the track on those labels (oracles,
    named so), over the same window."""
    preds = {}
    for model, cfg, prior, tag, variant in _temporal_variants(trained):
        for p in (
            with_variant(TemporalPredictor(model, cfg, prior, tag=tag), variant),
            with_variant(TemporalPredictor(model, cfg, prior, steps=0, tag=tag), variant),
            PartTrack(cfg.model.window_offsets, cfg.model.parts),
            PartTrack(
                cfg.model.window_offsets, cfg.model.parts, twist=TwistPrior(rotation_ridge_m2=RIGID_TRACK_RIDGE_M2)
            ),
            with_variant(TemporalPredictor(model, cfg, prior, oracle_labels=True, tag=tag), variant),
        ):
            preds[p.name] = p
    return preds


def segmentation_scores(trained: dict, shards: Path) -> dict:
    """Each temporal DiFF's part-label accuracy on frame K of every test pair, overall
    and per part (``diff_model.evaluation.metrics.segmentation_accuracy``), keyed by the model's name."""
    ds = open_split(shards, "test")
    names = list(ds.attrs().part_names)
    samples = [ds[i] for i in range(len(ds))]  # frame K's labels are all the head is scored on
    out = {}
    for model, cfg, prior, tag, _ in (v for v in _temporal_variants(trained) if v[1].model.parts):
        p = TemporalPredictor(model, cfg, prior, tag=tag)
        out[p.name] = segmentation_accuracy([p.segment(s) for s in samples], [s["part"] for s in samples], names)
    return out


def steps_sweep(model, cfg, shards: Path, sweep_steps, sweep_samples: int) -> dict:
    """EPE3D and time per sample of DiFF against the number of Euler steps."""
    sweep = {}
    for steps in sweep_steps:
        r = evaluate(
            {"DiFF": DiFFPredictor(model, cfg, "doppler", steps)},
            shards,
            "test",
            progress=False,
            max_samples=sweep_samples,
        )
        sweep[str(steps)] = {k: r["DiFF"]["aggregate"][k] for k in ("epe3d_mm", "time_ms", "samples")}
    return sweep


def paired_scores(per_sample: dict[str, list[dict]]) -> dict:
    """What results.json keeps of the per-pair errors: the intervals over test subjects,
    the per-subject table, the ablations' paired differences, and the columns themselves."""
    return {
        "intervals": method_intervals(per_sample),
        "per_subject": per_subject_table(per_sample),
        "ablation_pairs": {
            n: paired_against(per_sample, n, "DiFF")
            for n in per_sample
            if n in ABLATION_ROWS and n != "DiFF" or n.startswith(SEED_RUN)
        },
        "per_pair": per_pair_columns(per_sample),
    }
