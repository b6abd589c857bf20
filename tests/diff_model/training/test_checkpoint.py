"""diff_model.training.checkpoint: what a run saves and how a resume and every reader check it.
A checkpoint that needs more than tensors runs nothing; a crafted field is one line naming it."""

import json
import shutil
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from diff_model.cli import main as dm
from diff_model.config import CONFIGS, RunOptions
from diff_model.training.checkpoint import TrainingError
from diff_model.training.loop import train, train_unless_finished
from mmflow_data.prepare import PrepareConfig, prepare
from tests.conftest import one_line_error


class Payload:
    """Pickles to a call that creates a marker file when unpickled."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


@pytest.mark.slow
def test_hostile_checkpoint_runs_nothing(shard_dir, run_dir, tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil" / "checkpoint.pt"
    evil.parent.mkdir()
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    state["extra"] = Payload(marker)
    torch.save(state, evil)
    for args in (
        ["eval", "--shards", str(shard_dir), "--ckpt", str(evil)],
        ["predict", "--ckpt", str(evil), str(next(shard_dir.rglob("*.h5"))), "--frame", "0"],
        ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(evil.parent), "--resume"],
    ):
        one_line_error(CliRunner().invoke(dm, args), evil, "refused")
    assert not marker.exists()


def test_old_checkpoints_and_ones_without_config_are_refused(shard_dir, run_dir, tmp_path):
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    old = dict(state)
    old.pop("format")
    torch.save(old, tmp_path / "old.pt")
    one_line_error(
        CliRunner().invoke(dm, ["eval", "--shards", str(shard_dir), "--ckpt", str(tmp_path / "old.pt")]),
        "older version",
    )
    bare = {k: v for k, v in state.items() if k != "config"}
    torch.save(bare, tmp_path / "bare.pt")
    one_line_error(
        CliRunner().invoke(dm, ["eval", "--shards", str(shard_dir), "--ckpt", str(tmp_path / "bare.pt")]),
        "no model weights or config",
    )


@pytest.mark.slow
def test_train_refuses_to_replace_a_run(shard_dir, run_dir, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    before = (run / "checkpoint.pt").read_bytes()
    args = ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(run), "--epochs", "1"]
    one_line_error(CliRunner().invoke(dm, args), "--resume", "--overwrite")
    assert (run / "checkpoint.pt").read_bytes() == before
    r = CliRunner().invoke(dm, args + ["--overwrite"])
    assert r.exit_code == 0, r.output
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 1


@pytest.mark.slow
def test_train_epochs_zero_and_a_finished_resume(shard_dir, run_dir, tmp_path):
    r = CliRunner().invoke(
        dm, ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(tmp_path / "r"), "--epochs", "0"]
    )
    assert r.exit_code == 2 and "--epochs" in r.output
    run = tmp_path / "done"
    shutil.copytree(run_dir, run)
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"name": "tiny", "epochs": 1, "max_train_samples": 4}))
    r = CliRunner().invoke(
        dm, ["train", "--shards", str(shard_dir), "--config", str(cfg), "--out", str(run), "--resume"]
    )
    assert r.exit_code == 0 and "already trained to epoch 1 of 1" in r.output and "nan" not in r.output


def test_a_finished_run_of_another_config_is_not_taken_as_finished(shard_dir, run_dir):
    # the benchmark, the study and the recipe reuse a finished run folder: one of another
    # config would be reported under the new config's name
    cfg = replace(CONFIGS["tiny"], epochs=1, max_train_samples=4)
    assert train_unless_finished(shard_dir, cfg, run_dir) is None
    with pytest.raises(TrainingError, match=r"checkpoint.pt: holds a run of another config: sigma \(0.01"):
        train_unless_finished(shard_dir, replace(cfg, sigma=0.003), run_dir)
    assert train_unless_finished(shard_dir, replace(cfg, val_max_samples=2), run_dir) is None  # resumable field


def _first_moment(state):
    return next(iter(state["optimizer"]["state"].values()))


CRAFTED_CHECKPOINTS = {
    "epoch 'x'": (lambda s: s.update(epoch="x"), "'epoch' is 'x'"),
    "epoch -5": (lambda s: s.update(epoch=-5), "'epoch' is -5"),
    "samples_seen -1e12": (lambda s: s.update(samples_seen=-(10**12)), "'samples_seen'"),
    "step 3.0": (lambda s: s.update(step=3.0), "'step' is 3.0"),
    "an empty optimizer state": (lambda s: s.update(optimizer={}), "optimizer state does not fit"),
    "a moment of another shape": (lambda s: _first_moment(s).update(exp_avg=torch.zeros(7)), "'exp_avg' is shaped"),
    "a NaN moment": (lambda s: _first_moment(s)["exp_avg_sq"].fill_(float("nan")), "'exp_avg_sq' holds NaN"),
    "a garbage torch rng": (lambda s: s["rng"].update(torch=torch.zeros(3)), "random-generator state"),
    "a short numpy rng": (lambda s: s["rng"]["numpy"].update(keys=torch.zeros(5, dtype=torch.int64)), "random-gen"),
    "a short python rng": (lambda s: s["rng"]["python"].update(state=[1, 2]), "random-generator state"),
    "a missing weight": (
        lambda s: s["model"].pop(next(iter(s["model"]))),
        "the checkpoint's weights do not fit its config (missing ",
    ),
    "an unexpected weight": (lambda s: s["model"].update(extra=torch.zeros(2)), "(unexpected extra)"),
    "a weight of another shape": (
        lambda s: s["model"].update({k: torch.zeros(3, 1) for k in list(s["model"])[:2]}),
        "is (3, 1) in the checkpoint, ",
    ),
    "NaN weights": (
        lambda s: [v.fill_(float("nan")) for v in s["model"].values() if v.is_floating_point()],
        "hold NaN or inf",
    ),
}


@pytest.mark.parametrize("case", sorted(CRAFTED_CHECKPOINTS))
def test_a_crafted_resume_checkpoint_is_one_line_naming_its_field(shard_dir, run_dir, tmp_path, case):
    craft, needle = CRAFTED_CHECKPOINTS[case]
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    craft(state)
    torch.save(state, run / "checkpoint.pt")
    before = (run / "checkpoint.pt").read_bytes()
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"name": "tiny", "epochs": 2, "max_train_samples": 4}))
    args = ["train", "--shards", str(shard_dir), "--config", str(cfg), "--out", str(run), "--resume"]
    one_line_error(CliRunner().invoke(dm, args), run / "checkpoint.pt", needle)
    assert (run / "checkpoint.pt").read_bytes() == before


def test_a_checkpoint_of_nan_weights_is_not_scored(shard_dir, run_dir, tmp_path):
    """Not a "nan" score and exit 0."""
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    next(v for v in state["model"].values() if v.is_floating_point()).view(-1)[0] = float("inf")
    torch.save(state, tmp_path / "inf.pt")
    r = CliRunner().invoke(dm, ["eval", "--shards", str(shard_dir), "--ckpt", str(tmp_path / "inf.pt")])
    one_line_error(r, "inf.pt", "1 weight tensors hold NaN or inf")


def test_a_file_that_is_not_a_checkpoint_is_called_that(shard_dir, tmp_path):
    fake = tmp_path / "c.json"
    fake.write_text("{}")
    one_line_error(
        CliRunner().invoke(dm, ["eval", "--shards", str(shard_dir), "--ckpt", str(fake), "--out", str(tmp_path / "e")]),
        "not a checkpoint",
    )


@pytest.mark.slow
def test_resume_only_continues_its_own_data_and_weights(synth_root, shard_dir, tmp_path):
    run = tmp_path / "run"
    train(shard_dir, replace(CONFIGS["tiny"], epochs=1), run, RunOptions(progress=False))
    other = tmp_path / "other"
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train/sequence_0": "train", "test/lab1/sequence_0": "test"}))
    prepare(synth_root, other, PrepareConfig(split=str(split)), progress=False)
    one_line_error(
        CliRunner().invoke(
            dm, ["train", "--shards", str(other), "--config", "tiny", "--out", str(run), "--resume", "--epochs", "3"]
        ),
        "other training data",
    )
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    state["model"] = {k: v[..., :1] if v.ndim else v for k, v in state["model"].items()}
    torch.save(state, run / "checkpoint.pt")
    one_line_error(
        CliRunner().invoke(
            dm,
            ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(run), "--resume", "--epochs", "3"],
        ),
        "do not fit",
    )
