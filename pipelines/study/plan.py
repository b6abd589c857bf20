"""What a model study runs on: its synthetic datasets, each run's training config and
run folder."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diff_model.config import from_dict

#: The synthetic radar before its calibration to the real frame (angle spread, no range or
#: Doppler spread, whole body visible): the first study ran on it, so its datasets use it.
PRE_CALIBRATION_RADAR = {
    "spread_cells": 1,
    "range_spread_bins": 0,
    "doppler_spread_bins": 0,
    "threshold_db": 96.0,
    "dropout": 0.15,
    "lower_body": "visible",
}


#: The synthetic radars a study's datasets can use: the calibrated defaults, or the one before calibration.
STUDY_RADARS = ("calibrated", "pre-calibration")


@dataclass(frozen=True)
class StudyData:
    """The synthetic datasets: base (train_subjects x frames, plus validation and test
    subjects), the scaling sets s<S>_f<F> and the ideal-radar copy of base."""

    train_subjects: int = 48
    frames: int = 15
    val_subjects: int = 6
    val_frames: int = 30  # frames of every validation and test subject, whatever the training data
    seed: int = 2027
    sample_budget: int = 8000  # samples shown per run: epochs = ceil(budget / train pairs), at least 4
    config: str = "cpu"  # the base training config
    radar: str = "calibrated"  # one of STUDY_RADARS: the defaults, or PRE_CALIBRATION_RADAR


def dataset_shape(name: str, data: StudyData) -> tuple[int, int, bool]:
    """(train subjects, frames, ideal radar) of a dataset name."""
    if name == "base":
        return data.train_subjects, data.frames, False
    if name == "ideal":
        return data.train_subjects, data.frames, True
    s, f = name[1:].split("_f")
    return int(s), int(f), False


#: The override key that multiplies a run's sample budget (a study setting, not a config field).
BUDGET_TIMES = "budget_x"
#: Validation pairs scored after every epoch (evenly spaced over the val split).
VAL_PAIRS = 180


def run_config(overrides: dict, seed: int, pairs: int, data: StudyData, base_name: str = "cpu"):
    """The training config of one run: the base config, the overrides, the seed, the
    epochs of the sample budget (times the override ``budget_x``, default 1),
    validation on the val split."""

    budget = data.sample_budget * overrides.get(BUDGET_TIMES, 1)
    epochs = max(4, int(np.ceil(budget / max(pairs, 1))))
    d = {
        "name": base_name,
        **{k: v for k, v in overrides.items() if k not in ("model", BUDGET_TIMES)},
        "seed": seed,
        "epochs": epochs,
        "val_split": "val",
        "val_max_samples": VAL_PAIRS,
    }
    if "model" in overrides:
        d["model"] = overrides["model"]
    return from_dict(d)


def run_folder(factor: str, label: str, seed: int) -> str:
    """The run folder name of one study run."""
    return f"{factor}__{label}__seed{seed}".replace(" ", "_").replace("/", "-")
