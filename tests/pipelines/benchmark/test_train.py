"""The benchmark's trainings run in parallel worker processes: each unfinished run trained
once, its log handed back, and a second pass trains nothing."""

from dataclasses import replace

import pytest

from diff_model.config import CONFIGS, temporal_fields
from diff_model.training.checkpoint import CHECKPOINT, load_checkpoint
from mmflow_data.errors import UserError
from pipelines.benchmark import plan as benchmark_plan
from pipelines.benchmark.plan import variant_run
from pipelines.benchmark.train import parallel_trainings, pending_trainings, train_variants


def test_pending_trainings_count_a_shared_run_once_and_put_the_longest_first(tmp_path, monkeypatch):
    base = replace(CONFIGS["tiny"], epochs=1)
    monkeypatch.setitem(benchmark_plan.EVAL_VARIANTS, "DiFF t_end 0.5", ("DiFF", {"ode_end_time": 0.5}))
    plan = {
        "DiFF": ({}, "doppler"),
        "DiFF t_end 0.5": ({}, "doppler"),
        "long": ({**temporal_fields((-1, 1)), "epochs": 3}, "doppler"),
    }
    pending = pending_trainings(tmp_path, base, plan)
    assert list(pending) == ["long", "DiFF"]
    assert pending["long"][0].epochs == 3 and pending["DiFF"][1] == variant_run(tmp_path, "DiFF")


def test_parallel_trainings_train_each_run_once(shard_dir, tmp_path):
    base = replace(CONFIGS["tiny"], epochs=1, max_train_samples=4)
    plan = {"DiFF": ({}, "doppler"), "DiFF seed 7": ({"seed": 7}, "doppler")}
    trained, configs, logs = train_variants(tmp_path, shard_dir, base, plan, progress=False, jobs=2)
    assert set(trained) == set(logs) == set(plan) and all(log["train_seconds"] > 0 for log in logs.values())
    for name in plan:
        saved = load_checkpoint(variant_run(tmp_path, name) / CHECKPOINT)
        assert saved["epoch"] == 1 and saved["config"]["seed"] == configs[name]["seed"]
    assert configs["DiFF seed 7"]["seed"] == 7 != configs["DiFF"]["seed"]
    assert pending_trainings(tmp_path, base, plan) == {}
    assert train_variants(tmp_path, shard_dir, base, plan, progress=False, jobs=2)[2] == {}  # all finished


def test_a_failed_parallel_training_is_raised_as_its_own_error(tmp_path):
    base = replace(CONFIGS["tiny"], epochs=1)
    pending = {name: (base, tmp_path / "runs" / name) for name in ("a", "b")}
    with pytest.raises(UserError, match="no_shards"):
        parallel_trainings(pending, tmp_path / "no_shards", jobs=2)
