"""Whole recordings: every pair of a shard set (or of one split, or one shard file)
predicted sequence by sequence in frame order, into one predictions file
(``mmflow_data.predictions``); and that file read back as a predictor for ``evaluate``.

A causal DiFF-T predicts online here: the pairs of a sequence come in order of K, so
``TemporalPredictor`` encodes each frame once and keeps it for the pairs that follow.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from diff_model.config import latency_frames, protocol
from diff_model.data.clouds import cloud_rows, past_frames_held, subsample_cloud
from diff_model.data.pairs import open_split
from diff_model.predict.timing import stopwatch
from mmflow_data.errors import UserError
from mmflow_data.files import real
from mmflow_data.predictions import PairPrediction, Predictions, PredictionsInfo, shard_fingerprint
from mmflow_data.shards import ShardDataset


def prediction_info(pred, cfg, checkpoint: Path, split: str | None, shards: Path) -> PredictionsInfo:
    """What a predictions file records of its model and run."""
    return PredictionsInfo(
        method=pred.name,
        checkpoint=str(real(checkpoint)),
        protocol=protocol(cfg.model),
        latency_frames=latency_frames(cfg.model),
        prior=str(getattr(pred, "prior", "") or ""),
        steps=int(getattr(pred, "steps", 0) or 0),
        samples=int(getattr(pred, "samples", 1)),
        split=split or "",
        shard_root=str(real(shards)),
        device=str(getattr(pred, "device", "cpu")),
        threads=torch.get_num_threads(),
        batch=1,
    )


def pairs_to_predict(shards: Path, split: str | None, only_file: str | None, window_offsets=()):
    """The dataset of the pairs to predict (those ``evaluate`` scores: points in both
    frames), restricted to one shard file when ``only_file`` (relative) is given, with
    its samples in sequence order (file, then K)."""
    if only_file is not None and split is not None:
        held = {s["split"] for s in ShardDataset(shards).samples if s["file"] == only_file}
        if held and split not in held:
            raise UserError(f"{Path(shards) / only_file}: a shard of split {', '.join(sorted(held))}, not {split}")
    ds = open_split(shards, split, window_offsets=tuple(window_offsets))
    if only_file is not None:
        ds.samples = [s for s in ds.samples if s["file"] == only_file]
        if not ds.samples:
            raise UserError(f"{Path(shards) / only_file}: no pair with points in both frames to predict")
    ds.samples.sort(key=lambda s: (s["file"], s["k"]))
    return ds


def predict_pairs(pred, ds, progress: bool = True) -> tuple[dict[str, str], list[PairPrediction]]:
    """Every pair of ``ds`` through ``pred`` in order: the shard files' fingerprints and one
    PairPrediction per pair (with its time and, for a temporal model, the past frames its
    window held). A cloud beyond the evaluation's point limit is predicted on the same rows
    as ``evaluate`` scores (``cloud_rows``)."""
    with_spread = getattr(pred, "samples", 1) > 1
    past = [o for o in getattr(pred, "window_offsets", ()) if o < 0]
    pairs = []
    for i in tqdm(range(len(ds)), desc="predict", unit="pair", disable=not progress):
        entry = ds.samples[i]
        sample, _ = subsample_cloud(ds[i])
        with stopwatch() as ms:
            flow, std = pred.predict_spread(sample) if with_spread else (pred.predict(sample), None)
        rows = cloud_rows(entry["points"], entry["k"], 0)
        held = past_frames_held(sample, past) if past else None
        pairs.append(PairPrediction(entry["sequence"], entry["k"], entry["points"], rows, flow, std, ms(), held))
    files = {rel: shard_fingerprint(ds.out_dir / rel) for rel in sorted({s["file"] for s in ds.samples})}
    return files, pairs


class FilePredictor:
    """A predictions file behind the predictors' interface, for ``evaluate``: the flow it
    holds for each pair, under the name of the method that made it, with the prediction
    times the file records (``recorded_time_ms``)."""

    def __init__(self, predictions: Predictions, spread_scale: float = 1.0):
        self.predictions = predictions
        self.name = predictions.info.method
        self.samples = predictions.info.samples
        self.spread_scale = spread_scale
        self.prior = None  # the file's prior was applied when it was made
        self.device = predictions.info.device or "not recorded"  # where its pairs were predicted

    def _pair(self, sample: dict) -> PairPrediction:
        got = self.predictions.pair(sample["sequence"], sample["k"])
        if got is None or len(got.flow) != len(sample["pc1"]):
            raise UserError(
                f"{self.predictions.path}: holds no prediction of the {len(sample['pc1'])} points of pair "
                f"({sample['k']}, {sample['k'] + 1}) of {sample['sequence']}"
            )
        return got

    def predict(self, sample: dict) -> np.ndarray:
        return np.asarray(self._pair(sample).flow, np.float64)

    def recorded_time_ms(self, sample: dict) -> float | None:
        """The pair's prediction time as 'diff-model predict' measured it (None where the
        file records none): evaluation reports it in place of its own lookup time."""
        return self._pair(sample).time_ms

    def predict_spread(self, sample: dict) -> tuple[np.ndarray, np.ndarray]:
        got = self._pair(sample)
        if got.spread is None:
            raise UserError(f"{self.predictions.path}: holds no spread (predicted with --samples 1)")
        return np.asarray(got.flow, np.float64), np.asarray(got.spread, np.float64)
