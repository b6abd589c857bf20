"""diff_model.evaluation.evaluate through ``diff-model eval``: its reports and its errors."""

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner

from diff_model.cli import main as dm
from diff_model.config import CONFIGS, RunOptions
from diff_model.training.checkpoint import model_from_checkpoint
from diff_model.training.loop import train

TINY = CONFIGS["tiny"]


@pytest.mark.slow
def test_eval_cli_and_errors(shard_dir, tmp_path):
    cfg = replace(TINY, epochs=1, max_train_samples=4)
    train(shard_dir, cfg, tmp_path / "run", RunOptions(progress=False))
    ck = tmp_path / "run" / "checkpoint.pt"
    r = CliRunner().invoke(
        dm, ["eval", "--shards", str(shard_dir), "--ckpt", str(ck), "--steps", "2", "--gt-confidence"]
    )
    assert r.exit_code == 0, r.output
    assert "| DiFF |" in r.output and "| zero |" in r.output and "oracle" not in r.output
    assert "| bound <= 2 mm (trusted) |" in r.output and "| label margin < 2 cm (mislabel-prone) |" in r.output
    m = json.loads((tmp_path / "run" / "eval" / "metrics.json").read_text())
    assert m["methods"]["zero"]["aggregate"]["samples"] == 7
    assert set(m["methods"]["DiFF"]["aggregate"]["gt_confidence"]) == set(
        m["methods"]["zero"]["aggregate"]["gt_confidence"]
    )
    oracle = ["--steps", "1", "--prior", "radial_gt", "--baselines", ""]
    r = CliRunner().invoke(dm, ["eval", "--shards", str(shard_dir), "--ckpt", str(ck), *oracle])
    assert "oracle radial prior" in r.output
    # a checkpoint that does not fit the config
    with pytest.raises(ValueError, match="does not fit the config"):
        model_from_checkpoint(ck, replace(TINY, model=replace(TINY.model, width=32)))
    resume = ["--config", "tiny", "--out", str(tmp_path / "run"), "--resume", "--seed", "5"]
    r = CliRunner().invoke(dm, ["train", "--shards", str(shard_dir), *resume])
    assert r.exit_code != 0 and "cannot resume with another seed" in r.output and "Traceback" not in r.output
    # an empty split
    r = CliRunner().invoke(dm, ["eval", "--shards", str(shard_dir), "--ckpt", str(ck), "--split", "val"])
    assert r.exit_code != 0 and "no samples" in r.output
    # unknown schema version

    bad = tmp_path / "bad"
    shutil.copytree(shard_dir, bad)
    idx = json.loads((bad / "index.json").read_text())
    idx["schema_version"] = 7
    (bad / "index.json").write_text(json.dumps(idx))
    r = CliRunner().invoke(dm, ["eval", "--shards", str(bad), "--ckpt", str(ck)])
    assert r.exit_code != 0 and "schema version 7" in r.output
    # predict
    shard = next((shard_dir / "test").rglob("*.h5"))
    r = CliRunner().invoke(
        dm, ["predict", "--ckpt", str(ck), str(shard), "--frame", "2", "--steps", "2", "--out", str(tmp_path / "p.npy")]
    )
    assert r.exit_code == 0, r.output
    assert np.load(tmp_path / "p.npy").shape[1] == 3
