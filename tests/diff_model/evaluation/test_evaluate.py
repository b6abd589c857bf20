"""diff_model.evaluation.evaluate through ``diff-model eval``: its reports and its errors."""

import json
import shutil
from dataclasses import replace

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from diff_model.cli import main as dm
from diff_model.config import CONFIGS, RunOptions
from diff_model.data.clouds import MAX_EVAL_POINTS, subsample_cloud
from diff_model.training.checkpoint import model_from_checkpoint
from diff_model.training.loop import train
from tests.conftest import one_line_error, replace_dataset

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
    one_line_error(r, "has no split 'val' (its splits: ", "train (", "test (")
    train_shard = next((shard_dir / "train").rglob("*.h5"))
    r = CliRunner().invoke(dm, ["predict", "--ckpt", str(ck), str(train_shard), "--split", "test"])
    one_line_error(r, f"{train_shard}: a shard of split train, not test")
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


def test_eval_steps_must_be_positive(shard_dir, run_dir):
    for steps in ("0", "-2"):
        r = CliRunner().invoke(
            dm, ["eval", "--shards", str(shard_dir), "--ckpt", str(run_dir / "checkpoint.pt"), "--steps", steps]
        )
        assert r.exit_code == 2 and "--steps" in r.output and "Traceback" not in r.output


@pytest.mark.slow
def test_evaluation_names_bad_pairs_and_bounds_huge_clouds(own_shards, tmp_path):
    run = tmp_path / "run"
    train(own_shards, replace(TINY, epochs=1, max_train_samples=4), run, RunOptions(progress=False))
    ckpt = run / "checkpoint.pt"
    no_flow = tmp_path / "no_flow"
    shutil.copytree(own_shards, no_flow)
    shard = next((own_shards / "test").rglob("*.h5"))
    with h5py.File(shard, "r") as f:
        points = f["points"][()]
    points[0, 0] = np.inf
    replace_dataset(shard, "points", points)
    one_line_error(
        CliRunner().invoke(
            dm, ["eval", "--shards", str(own_shards), "--ckpt", str(ckpt), "--out", str(tmp_path / "e")]
        ),
        shard,
        "frame 0: points holds NaN or inf",
    )
    with h5py.File(next((no_flow / "test").rglob("*.h5")), "r+") as f:
        f["flow_valid"][...] = False
    one_line_error(
        CliRunner().invoke(dm, ["eval", "--shards", str(no_flow), "--ckpt", str(ckpt), "--out", str(tmp_path / "e")]),
        "no pair of the test split has valid",
    )
    rng = np.random.default_rng(0)
    n = MAX_EVAL_POINTS + 50
    big = {
        "k": 4,
        "pc1": rng.normal(size=(n, 3)),
        "flow": rng.normal(size=(n, 3)),
        "flow_valid": np.ones(n, bool),
        "feat1": rng.normal(size=(n, 2)),
        "pc2": rng.normal(size=(10, 3)),
        "feat2": rng.normal(size=(10, 2)),
    }
    cut, was_cut = subsample_cloud(big)
    again, _ = subsample_cloud(big)
    assert was_cut and len(cut["pc1"]) == len(cut["flow"]) == MAX_EVAL_POINTS and len(cut["pc2"]) == 10
    assert np.array_equal(cut["pc1"], again["pc1"])  # seeded: every method sees the same rows
    rows = [np.flatnonzero((big["pc1"] == p).all(1))[0] for p in cut["pc1"][:20]]
    assert rows == sorted(rows) and np.array_equal(cut["flow"][:20], big["flow"][rows])


def test_every_row_is_scored_against_the_truth_on_the_same_returns(shard_dir):
    """On synthetic shards each row is scored against flow_true as well: the annotated
    flow's error there is the annotation's own, and zero flow's is the true motion's size."""
    from diff_model.data.pairs import open_split
    from diff_model.evaluation.evaluate import evaluate
    from diff_model.predict.baselines import AnnotatedFlow, ZeroFlow

    res = evaluate({"a": AnnotatedFlow(), "z": ZeroFlow()}, shard_dir, "test", progress=False, warmup=0)
    samples = [subsample_cloud(s)[0] for s in open_split(shard_dir, "test")]
    own, size = [], []
    for s in samples:
        ok = np.asarray(s["flow_valid"], bool)
        truth = np.asarray(s["flow_true"], np.float64)[ok]
        own.append(np.linalg.norm(np.asarray(s["flow"], np.float64)[ok] - truth, axis=1).mean() * 1000)
        size.append(np.linalg.norm(truth, axis=1).mean() * 1000)
    a, z = res["a"]["aggregate"], res["z"]["aggregate"]
    assert a["epe3d_mm"] == 0.0 and a["vs_truth"]["samples"] == len(samples)
    assert a["vs_truth"]["epe3d_mm"] == pytest.approx(np.mean(own)) and np.mean(own) > 0
    assert z["vs_truth"]["epe3d_mm"] == pytest.approx(np.mean(size))


def test_shards_without_truth_have_no_truth_scores(own_shards):
    from diff_model.evaluation.evaluate import evaluate
    from diff_model.predict.baselines import ZeroFlow

    for shard in own_shards.rglob("*.h5"):
        with h5py.File(shard, "r+") as f:
            del f["flow_true"]
            del f["frames/present/flow_true"]
    res = evaluate({"z": ZeroFlow()}, own_shards, "test", progress=False, warmup=0)
    assert "vs_truth" not in res["z"]["aggregate"] and "epe3d_mm_vs_truth" not in res["z"]["per_sample"][0]
