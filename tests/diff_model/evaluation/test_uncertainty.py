"""DiFF's spread over several starts, and the calibration arithmetic behind its report."""

from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner

from diff_model.cli import main as dm
from diff_model.cli import spread_sentence
from diff_model.config import CONFIGS, RunOptions
from diff_model.evaluation.evaluate import evaluate
from diff_model.evaluation.uncertainty import (
    auroc,
    calibration_scale,
    chi3_median,
    coverage,
    nominal_coverage,
    uncertainty_summary,
)
from diff_model.predict.methods import predictor_for
from diff_model.predict.spread import spread
from diff_model.training.checkpoint import model_from_checkpoint
from diff_model.training.loop import train
from tests.conftest import assert_drawn_png, eval_args


def test_a_true_gaussian_spread_is_calibrated():
    rng = np.random.default_rng(0)
    s = rng.uniform(0.001, 0.01, 20000)
    errors = np.linalg.norm(rng.normal(size=(20000, 3)) * s[:, None], axis=1)
    got = coverage(errors, s, [1.0, 2.0])
    assert np.allclose(got, nominal_coverage([1.0, 2.0]), atol=0.01)
    assert nominal_coverage(1.0) == pytest.approx(0.1987, abs=1e-3)
    assert nominal_coverage(2.0) == pytest.approx(0.7385, abs=1e-3) and chi3_median() == pytest.approx(1.5382, abs=1e-4)
    # too small a spread by 3x: the fitted factor finds the 3 back
    assert calibration_scale(errors, s / 3) == pytest.approx(3.0, rel=0.03)


def test_spread_of_samples():
    flows = np.array([[[0.0, 0, 0]], [[2.0, 0, 0]], [[4.0, 0, 0]]])
    mean, std, radius = spread(flows)
    assert np.allclose(mean, [[2, 0, 0]]) and np.allclose(std, [[2, 0, 0]])
    assert np.allclose(radius, [np.sqrt(4 / 3)])
    assert np.all(spread(flows[:1])[1] == 0)


def test_auroc_equals_the_share_of_correctly_ordered_pairs():
    rng = np.random.default_rng(1)
    scores = rng.integers(0, 5, 60).astype(float)  # ties on purpose
    y = rng.random(60) < 0.3
    pos, neg = scores[y], scores[~y]
    brute = np.mean([(p > n) + 0.5 * (p == n) for p in pos for n in neg])
    assert auroc(scores, y) == pytest.approx(brute)
    assert auroc(scores, np.zeros(60, bool)) is None


@pytest.mark.slow
def test_eval_with_samples_reports_the_spread(shard_dir, tmp_path):

    train(shard_dir, replace(CONFIGS["tiny"], epochs=1), tmp_path / "run", RunOptions(progress=False))
    model, cfg = model_from_checkpoint(tmp_path / "run" / "checkpoint.pt")
    one = predictor_for(model, cfg)
    many = predictor_for(model, cfg, samples=4, spread_scale=2.0)
    res = evaluate({"one": one, "many": many}, shard_dir, "test", progress=False, max_samples=3, warmup=0)
    u = res["many"]["aggregate"]["uncertainty"]
    assert "mean of 4 samples" in many.name and u["scale"] == 2.0 and u["radius_median_mm"] > 0
    assert 0 <= u["coverage"]["1sigma"]["observed"] <= u["coverage"]["2sigma"]["observed"] <= 1
    assert "uncertainty" not in res["one"]["aggregate"]
    ds_sample = __import__("diff_model.data.pairs", fromlist=["open_split"]).open_split(shard_dir, "test")[0]
    mean, std = many.predict_spread(ds_sample)
    assert mean.shape == std.shape == ds_sample["pc1"].shape and np.all(std > 0)
    with pytest.raises(Exception, match="only DiFF"):
        predictor_for(model, replace(cfg, method="flot"), samples=2)


@pytest.mark.slow
def test_predict_writes_the_spread_beside_the_flow(shard_dir, tmp_path):

    train(shard_dir, replace(CONFIGS["tiny"], epochs=1), tmp_path / "run", RunOptions(progress=False))
    shard = next((shard_dir / "test").rglob("*.h5"))
    out = tmp_path / "p.npy"
    r = CliRunner().invoke(
        dm,
        [
            "predict",
            "--ckpt",
            str(tmp_path / "run" / "checkpoint.pt"),
            str(shard),
            "--frame",
            "2",
            "--out",
            str(out),
            "--samples",
            "3",
        ],
    )
    assert r.exit_code == 0, r.output
    flow, sp = np.load(out), np.load(tmp_path / "p_spread.npy")
    assert sp.shape == (len(flow), 4) and np.allclose(sp[:, 3], np.sqrt((sp[:, :3] ** 2).mean(1)), atol=1e-6)
    r = CliRunner().invoke(
        dm,
        eval_args(
            shard_dir,
            tmp_path / "run" / "checkpoint.pt",
            tmp_path / "ev",
            "--steps",
            "2",
            "--samples",
            "3",
            "--baselines",
            "",
        ),
    )
    assert r.exit_code == 0, r.output
    assert "AUROC" in r.output
    assert_drawn_png(tmp_path / "ev" / "reliability.png")


def test_the_eval_line_reads_the_summary():

    rng = np.random.default_rng(2)
    truth = rng.normal(scale=0.01, size=(500, 3))
    r = rng.uniform(0.001, 0.003, 500)
    errors = np.linalg.norm(rng.normal(size=(500, 3)) * r[:, None], axis=1)
    line = spread_sentence(uncertainty_summary(errors, r, truth))
    assert "within 1 sigma" in line and "nominal 19.9 %" in line and "AUROC" in line
    assert spread_sentence(uncertainty_summary(errors, np.zeros(500), truth)) == "spread: all zero"
