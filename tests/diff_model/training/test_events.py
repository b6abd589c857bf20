"""diff_model.training.events: TensorBoard event files of a run, read back with
tensorboard's own EventAccumulator and held against metrics.jsonl."""

import errno
import json
import sys
from dataclasses import replace
from types import SimpleNamespace

import pytest
from click.testing import CliRunner
from tensorboard.backend.event_processing.event_accumulator import SCALARS, TENSORS, EventAccumulator

from diff_model.cli import main as dm
from diff_model.config import CONFIGS, RunOptions
from diff_model.training import events, loop
from diff_model.training.checkpoint import load_checkpoint
from diff_model.training.loop import train
from tests.conftest import one_line_error

TINY = replace(CONFIGS["tiny"], max_train_samples=8, log_every=1)
QUIET = RunOptions(progress=False)


def read_events(folder) -> EventAccumulator:
    """Every scalar and text of an event folder, as TensorBoard loads it (no sampling)."""
    acc = EventAccumulator(str(folder), size_guidance={SCALARS: 0, TENSORS: 0})
    acc.Reload()
    return acc


def scalar_steps(acc: EventAccumulator, tag: str) -> dict[int, float]:
    return {e.step: e.value for e in acc.Scalars(tag)}


def metrics_log(run) -> list[dict]:
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]


def assert_events_match_log(acc: EventAccumulator, log: list[dict]) -> None:
    """Every numeric field of every epoch line, and of every step record, is in the events
    at the step it names, with its value (float32 in the file)."""
    for line in log:
        for tag, value in events.epoch_scalars(line).items():
            assert scalar_steps(acc, tag)[line["step"]] == pytest.approx(value, rel=1e-6, abs=1e-30), tag
        for record in line["steps"]:
            for tag, value in events.step_scalars(record).items():
                assert scalar_steps(acc, tag)[record["step"]] == pytest.approx(value, rel=1e-6, abs=1e-30), tag


@pytest.mark.slow
def test_a_temporal_run_logs_every_scalar_at_the_steps_of_its_metrics_log(val_shards, tmp_path):
    cfg = replace(CONFIGS["tiny-t-causal"], max_train_samples=4, val_split="val", val_max_samples=2)
    train(val_shards, cfg, tmp_path / "run", QUIET)
    log, acc = metrics_log(tmp_path / "run"), read_events(tmp_path / "run" / events.EVENTS_DIR)
    assert_events_match_log(acc, log)
    scalars = set(acc.Tags()["scalars"])
    assert {"train/loss", "train/loss_flow", "train/loss_seg", "train/lr", "train/samples_per_s"} <= scalars
    assert {"val/epe3d_mm", "val/acc3d_strict", "val/acc3d_relax", "val/part_accuracy"} <= scalars
    assert {"val_doppler/epe3d_mm", "epoch/loss", "epoch/lr", "epoch/samples_per_s"} <= scalars
    # every step of every epoch, log_every = 1 in the tiny configs
    assert sorted(scalar_steps(acc, "train/loss")) == list(range(1, log[-1]["step"] + 1))
    assert all(0.0 <= e["val_part_accuracy"] <= 100.0 for e in log)
    texts = {t.split("/text_summary")[0] for t in acc.Tags()["tensors"]}
    assert texts == {"run/config", "run/commit", "run/data"}
    config = acc.Tensors("run/config/text_summary")[0].tensor_proto.string_val[0].decode()
    assert '"name": "tiny-t-causal"' in config
    data = acc.Tensors("run/data/text_summary")[0].tensor_proto.string_val[0].decode()
    assert "- train pairs: 4" in data


def test_metrics_fields_get_tags_by_their_group():
    line = {"epoch": 2, "step": 8, "loss": 0.5, "device": "cpu", "val_epe3d_mm": 3.0, "val_doppler_epe3d_mm": 4.0}
    line.update(steps=[{"step": 7}], flag=True)
    assert events.epoch_scalars(line) == {"epoch/loss": 0.5, "val/epe3d_mm": 3.0, "val_doppler/epe3d_mm": 4.0}
    assert events.step_scalars({"step": 3, "loss": 1.0, "lr": 0.1}) == {"train/loss": 1.0, "train/lr": 0.1}


@pytest.mark.slow
def test_a_resumed_run_continues_its_events_at_the_next_step(shard_dir, tmp_path):
    run = tmp_path / "run"
    cfg = replace(TINY, epochs=2)
    train(shard_dir, cfg, run, QUIET, stop_after_epoch=1)
    first = metrics_log(run)[-1]["step"]
    # an interrupted second epoch logged a step past the checkpoint, then died
    stray = events.EventLog(run / events.EVENTS_DIR, first + 1)
    stray.scalars(first + 1, {"train/loss": 999.0})
    stray.close()
    train(shard_dir, cfg, run, QUIET, resume=True)
    log, acc = metrics_log(run), read_events(run / events.EVENTS_DIR)
    assert len(log) == 2
    losses = scalar_steps(acc, "train/loss")
    assert sorted(losses) == list(range(1, log[-1]["step"] + 1))  # each step once, continuing at first + 1
    assert 999.0 not in losses.values()
    assert [e.step for e in acc.Scalars("epoch/loss")] == [first, log[-1]["step"]]
    assert_events_match_log(acc, log)
    assert len(list((run / events.EVENTS_DIR).glob(events.EVENTS_PREFIX + "*"))) == 3


@pytest.mark.slow
def test_no_tensorboard_writes_no_events_and_a_log_dir_takes_them(shard_dir, tmp_path):
    args = ["train", "--shards", str(shard_dir), "--config", "tiny", "--epochs", "1"]
    r = CliRunner().invoke(dm, args + ["--out", str(tmp_path / "a"), "--no-tensorboard"])
    assert r.exit_code == 0, r.output
    assert not (tmp_path / "a" / events.EVENTS_DIR).exists()
    r = CliRunner().invoke(dm, args + ["--out", str(tmp_path / "b"), "--log-dir", str(tmp_path / "tb" / "b")])
    assert r.exit_code == 0, r.output
    assert not (tmp_path / "b" / events.EVENTS_DIR).exists()
    assert read_events(tmp_path / "tb" / "b").Scalars("epoch/loss")[0].step == metrics_log(tmp_path / "b")[0]["step"]


def test_a_log_dir_inside_the_shards_or_through_a_symlink_is_refused(shard_dir, tmp_path):
    args = ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(tmp_path / "run")]
    one_line_error(CliRunner().invoke(dm, args + ["--log-dir", str(shard_dir / "tb")]), str(shard_dir))
    (tmp_path / "link").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    (tmp_path / "elsewhere").mkdir()
    one_line_error(CliRunner().invoke(dm, args + ["--log-dir", str(tmp_path / "link")]), "is a symlink")
    assert not (tmp_path / "run" / "checkpoint.pt").exists() and not any((tmp_path / "elsewhere").iterdir())


def test_a_missing_tensorboard_package_is_one_line_at_the_start(shard_dir, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboard.summary.writer.record_writer", None)
    args = ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(tmp_path / "run")]
    one_line_error(CliRunner().invoke(dm, args), "pip install tensorboard, or pass --no-tensorboard")
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


@pytest.mark.slow
def test_a_full_disk_while_logging_ends_the_run_in_one_line_with_the_checkpoint_intact(
    shard_dir, tmp_path, monkeypatch
):
    """The disk fills after epoch 1's checkpoint: the next event write fails (ENOSPC)."""
    full = []
    tb = events.tensorboard_api()

    class FillingRecordWriter(tb.RecordWriter):
        def write(self, data):
            if full:
                raise OSError(errno.ENOSPC, "No space left on device")
            super().write(data)

    monkeypatch.setattr(
        events, "tensorboard_api", lambda: SimpleNamespace(**{**vars(tb), "RecordWriter": FillingRecordWriter})
    )
    save = loop.save_checkpoint
    monkeypatch.setattr(loop, "save_checkpoint", lambda *a: save(*a) or full.append(True))
    run = tmp_path / "run"
    r = CliRunner().invoke(dm, ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(run)])
    one_line_error(r, "no space left on the device")
    assert "the checkpoint of the last finished epoch is intact" in r.output
    assert load_checkpoint(run / "checkpoint.pt")["epoch"] == 1
    last = train(shard_dir, CONFIGS["tiny"], run, replace(QUIET, tensorboard=False), resume=True)
    assert last["epochs_run"] == 1 and load_checkpoint(run / "checkpoint.pt")["epoch"] == 2
