"""Whole-recording predictions: ``diff-model predict`` into one predictions file, scored by
``eval --predictions`` to the numbers of ``eval --ckpt``, streamed causal predictions equal
to pair-by-pair ones, and the file's bad inputs refused in one line."""

import json
import shutil
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from diff_model.cli import main as dm
from diff_model.config import CONFIGS, HAND_BUILT_TRACK, RunOptions
from diff_model.data.clouds import subsample_cloud
from diff_model.data.pairs import open_split
from diff_model.predict.methods import predictor_for
from diff_model.predict.stream import pairs_to_predict, predict_pairs
from diff_model.training.checkpoint import model_from_checkpoint
from diff_model.training.loop import train
from mmflow_data.predictions import Predictions, PredictionsError, frame_flow
from mmflow_data.shards import write_index
from tests.conftest import eval_args, one_line_error, predict_args

TINY = replace(CONFIGS["tiny"], epochs=1, max_train_samples=4)


def _train(shards, config, out):
    r = CliRunner().invoke(
        dm, ["train", "--shards", str(shards), "--config", config, "--out", str(out), "--epochs", "1"]
    )
    assert r.exit_code == 0, r.output
    return out / "checkpoint.pt"


@pytest.fixture(scope="module")
def causal_ckpt(shard_dir, tmp_path_factory):
    folder = tmp_path_factory.mktemp("causal")
    (folder / "hand_built.json").write_text(json.dumps({"name": "tiny-t-causal", **HAND_BUILT_TRACK}))
    return _train(shard_dir, str(folder / "hand_built.json"), folder / "run")


@pytest.fixture(scope="module")
def learned_causal_ckpt(shard_dir, tmp_path_factory):
    return _train(shard_dir, "tiny-t-causal", tmp_path_factory.mktemp("learned") / "run")


@pytest.fixture(scope="module")
def pair_ckpt(shard_dir, tmp_path_factory):
    return _train(shard_dir, "tiny", tmp_path_factory.mktemp("pair") / "run")


def _predict(ckpt, target, out, *options):
    r = CliRunner().invoke(dm, ["predict", "--ckpt", str(ckpt), str(target), "--out", str(out), *options])
    assert r.exit_code == 0, r.output
    return Predictions(out)


def _metrics(path):
    return {name: m["aggregate"] for name, m in json.loads(path.read_text())["methods"].items()}


@pytest.mark.slow
@pytest.mark.parametrize("which", ["pair", "causal"])
def test_eval_of_a_predictions_file_gives_the_numbers_of_eval_of_its_checkpoint(
    which, pair_ckpt, causal_ckpt, shard_dir, tmp_path
):
    ckpt = {"pair": pair_ckpt, "causal": causal_ckpt}[which]
    pred = _predict(ckpt, shard_dir, tmp_path / "p.h5", "--split", "test")
    assert len(pred) == len(open_split(shard_dir, "test"))
    r = CliRunner().invoke(dm, eval_args(shard_dir, ckpt, tmp_path / "a", "--baselines", ""))
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(
        dm,
        [
            "eval",
            "--shards",
            str(shard_dir),
            "--predictions",
            str(tmp_path / "p.h5"),
            "--out",
            str(tmp_path / "b"),
            "--baselines",
            "",
        ],
    )
    assert r.exit_code == 0, r.output
    a, b = _metrics(tmp_path / "a" / "metrics.json"), _metrics(tmp_path / "b" / "metrics.json")
    assert a.keys() == b.keys() and len(a) == 1
    (name,) = a
    for key in ("epe3d_mm", "acc3d_strict", "acc3d_relax", "point_epe_p95_mm", "point_epe_p99_mm"):
        assert a[name][key] == pytest.approx(b[name][key], rel=1e-12, abs=1e-12), key
    # the time is the one predict measured and recorded, not eval's lookup of the file
    times = [pred.pair(s["sequence"], s["k"]).time_ms for s in open_split(shard_dir, "test").samples]
    assert all(t > 0 for t in times) and b[name]["time_ms"] == pytest.approx(np.mean(times), rel=1e-9)
    assert (pred.info.device, pred.info.threads, pred.info.batch) == ("cpu", torch.get_num_threads(), 1)
    assert b[name]["device"] == "cpu"
    assert f"| {b[name]['time_ms']:.2f} |" in (tmp_path / "b" / "table.md").read_text()


@pytest.mark.slow
def test_eval_of_a_predictions_file_without_times_shows_none(pair_ckpt, shard_dir, tmp_path):
    _predict(pair_ckpt, shard_dir, tmp_path / "p.h5", "--split", "test")
    with h5py.File(tmp_path / "p.h5", "a") as f:  # as a file written before predict recorded its times
        del f["pairs/time_ms"]
    r = CliRunner().invoke(
        dm,
        ["eval", "--shards", str(shard_dir), "--predictions", str(tmp_path / "p.h5"), "--out", str(tmp_path / "b")]
        + ["--baselines", "zero"],
    )
    assert r.exit_code == 0, r.output
    metrics = _metrics(tmp_path / "b" / "metrics.json")
    model = next(name for name in metrics if name != "zero")
    assert "time_ms" not in metrics[model] and "time_ms" in metrics["zero"]
    row = next(line for line in (tmp_path / "b" / "table.md").read_text().splitlines() if line.startswith(f"| {model}"))
    assert row.rstrip().endswith("| – |")


@pytest.mark.slow
@pytest.mark.parametrize("learned", [False, True], ids=["hand-built track", "learned track"])
def test_a_streamed_causal_prediction_equals_one_made_pair_by_pair(
    learned, causal_ckpt, learned_causal_ckpt, shard_dir
):
    """The stream keeps each frame's encoding across the pairs of a sequence; a fresh
    predictor for every pair encodes everything anew. Both give the same flow, with the
    hand-built or the learned track."""
    model, cfg = model_from_checkpoint(learned_causal_ckpt if learned else causal_ckpt)
    assert (cfg.model.track_head > 0) == learned
    ds = pairs_to_predict(shard_dir, "test", None, cfg.model.window_offsets)
    _, streamed = predict_pairs(predictor_for(model, cfg), ds, progress=False)
    assert len(streamed) == len(ds) > 3
    for i, got in enumerate(streamed):
        fresh = predictor_for(model, cfg).predict(subsample_cloud(ds[i])[0])
        np.testing.assert_allclose(got.flow, fresh, rtol=0, atol=1e-6)


@pytest.mark.slow
def test_a_window_longer_than_its_sequence_still_predicts_every_pair(causal_ckpt, shard_dir, tmp_path):
    """An 8-frame window over a sequence of a few frames: every pair is predicted, the
    frames before the first masked, and every row has a finite flow."""
    shard = next((shard_dir / "test").rglob("*.h5"))
    with h5py.File(shard, "r") as f:
        ks, has_flow, sequence = f["frames/k"][()], f["frames/has_flow"][()], str(f.attrs["sequence"])
    pred = _predict(causal_ckpt, shard, tmp_path / "p.h5")
    pairs = [int(k) for k, flow in zip(ks, has_flow) if flow and k + 1 in ks]
    assert len(pred) == len(pairs) and len(pairs) < 8
    for k in pairs:
        assert np.isfinite(frame_flow(pred.pair(sequence, k))).all()


@pytest.mark.slow
def test_bad_predictions_files_are_refused_in_one_line(pair_ckpt, shard_dir, own_shards, tmp_path):
    def eval_of(path, shards=shard_dir):
        args = ["eval", "--shards", str(shards), "--predictions", str(path), "--out", str(tmp_path / "e")]
        args += ["--split", "train", "--baselines", ""]
        return CliRunner().invoke(dm, args)

    one = next((shard_dir / "train").rglob("*.h5"))
    part = _predict(pair_ckpt, one, tmp_path / "one.h5")
    assert part.info.protocol == "two-frame" and part.info.checkpoint == str(pair_ckpt.resolve())
    whole = tmp_path / "whole.h5"
    _predict(pair_ckpt, shard_dir, whole, "--split", "train")
    # made for one sequence, scored on a split of two
    cases = {"has no prediction for shard": (tmp_path / "one.h5", shard_dir)}
    rewritten = own_shards.parent / "rewritten"
    shutil.copytree(own_shards, rewritten)
    for shard in rewritten.rglob("*.h5"):
        with h5py.File(shard, "a") as f:
            f.attrs["created"] = "another day"
    cases["another version of shard"] = (whole, rewritten)  # the same names, re-prepared shards
    not_ours = tmp_path / "not_ours.h5"
    with h5py.File(not_ours, "w") as f:
        f["x"] = 1
    cases["not a predictions file"] = (not_ours, shard_dir)
    for expected, (path, shards) in cases.items():
        r = eval_of(path, shards)
        assert r.exit_code == 2 and expected in r.output and "Traceback" not in r.output, (expected, r.output)
        assert len(r.output.strip().splitlines()) == 1, r.output
    r = CliRunner().invoke(dm, ["eval", "--shards", str(shard_dir), "--out", str(tmp_path / "e")])
    assert r.exit_code == 2 and "exactly one of --ckpt and --predictions" in r.output
    r = CliRunner().invoke(dm, ["predict", "--ckpt", str(pair_ckpt), str(shard_dir), "--out", str(whole)])
    assert r.exit_code == 2 and "--overwrite" in r.output


def test_a_predictions_file_with_nan_is_refused(tmp_path):
    from mmflow_data.predictions import PairPrediction, PredictionsInfo, write_predictions

    good = PairPrediction("s", 0, 2, np.arange(2), np.zeros((2, 3)))
    write_predictions(tmp_path / "p.h5", PredictionsInfo(method="m"), {"a.h5": "f"}, [good])
    assert Predictions(tmp_path / "p.h5").pair("s", 0).frame_points == 2
    with pytest.raises(PredictionsError, match="NaN or inf"):
        write_predictions(
            tmp_path / "q.h5",
            PredictionsInfo(method="m"),
            {},
            [PairPrediction("s", 0, 2, np.arange(2), np.full((2, 3), np.nan))],
        )
    with h5py.File(tmp_path / "p.h5", "a") as f:
        f["rows/flow"][0, 0] = np.inf
    with pytest.raises(PredictionsError, match=r"p.h5: damaged predictions file \(its flow holds NaN or inf\)"):
        Predictions(tmp_path / "p.h5")


@pytest.mark.slow
def test_predict_on_an_empty_crop(own_shards, tmp_path):
    run = tmp_path / "run"
    train(own_shards, TINY, run, RunOptions(progress=False))
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r+") as f:  # frame 0 holds no row: its rows become frame 1's
        off = f["frames/offset"][()]
        assert off[1] > 0
        off[1] = 0
        f["frames/offset"][...] = off
    write_index(own_shards, sorted(own_shards.rglob("*.h5")))  # the index as prepare would write it
    one_line_error(
        CliRunner().invoke(dm, predict_args(run / "checkpoint.pt", shard, 0, tmp_path / "p.npy")), "empty crop"
    )
    assert not (tmp_path / "p.npy").exists()


@pytest.mark.slow
def test_a_causal_models_pairs_are_scored_and_named_by_the_past_frames_they_had(causal_ckpt, shard_dir, tmp_path):
    """The synthetic test sequence starts at frame 0 with no gap: pair K's window held
    min(K, 6) of the causal window's 6 past frames."""
    r = CliRunner().invoke(
        dm, ["predict", "--ckpt", str(causal_ckpt), str(shard_dir), "--split", "test", "--out", str(tmp_path / "p.h5")]
    )
    assert r.exit_code == 0, r.output
    samples = open_split(shard_dir, "test").samples
    pred = Predictions(tmp_path / "p.h5")
    assert [pred.pair(s["sequence"], s["k"]).past_frames for s in samples] == [min(s["k"], 6) for s in samples]
    short = [s["k"] for s in samples if s["k"] < 6]
    assert f"note: {len(short)} of {len(samples)} pairs were predicted with a partial window" in r.output
    assert f"K = {', '.join(map(str, short))}" in r.output
    r = CliRunner().invoke(dm, eval_args(shard_dir, causal_ckpt, tmp_path / "e", "--baselines", "doppler"))
    assert r.exit_code == 0, r.output
    methods = json.loads((tmp_path / "e" / "metrics.json").read_text())["methods"]
    model = next(n for n in methods if n != "doppler")
    rows = methods[model]["by_history"]
    assert [row["past_frames"] for row in rows] == sorted({min(s["k"], 6) for s in samples})
    for row in rows:
        ks = [s["k"] for s in samples if min(s["k"], 6) == row["past_frames"]]
        assert row["pairs"] == len(ks)
        for name in (model, "doppler"):
            per = [m["epe3d_mm"] for m in methods[name]["per_sample"] if m["k"] in ks]
            assert row["epe3d_mm"][name] == pytest.approx(np.mean(per), rel=1e-12)
    assert f"by the past frames {model}'s window held" in (tmp_path / "e" / "table.md").read_text()


def _good_file(path):
    """Two pairs of three rows each, with a spread, times and past frames."""
    from mmflow_data.predictions import PairPrediction, PredictionsInfo, write_predictions

    pairs = [
        PairPrediction(s, k, 4, np.array([0, 2, 3]), np.full((3, 3), 0.01), np.full((3, 3), 0.002), 1.5, 2)
        for s, k in (("s", 0), ("s", 1))
    ]
    write_predictions(path, PredictionsInfo(method="m", samples=4), {"a.h5": "f"}, pairs)
    return path


def _replace(name, data):
    def edit(f):
        del f[name]
        f[name] = data

    return edit


def _delete(name):
    def edit(f):
        del f[name]

    return edit


def _attr(name, value):
    def edit(f):
        f.attrs[name] = value

    return edit


#: A hand-edited predictions file's fault -> the edit that makes it.
DAMAGE = {
    "rows/flow is shaped (6, 2)": _replace("rows/flow", np.zeros((6, 2))),
    "a row index lies beyond its frame": _replace("rows/row", np.array([0, 2, 9, 0, 1, 2], np.uint32)),
    "no dataset rows/flow": _delete("rows/flow"),
    "rows/flow is shaped (6, 3) of object": _replace(
        "rows/flow", np.array([["a"] * 3] * 6, dtype=object).astype(h5py.string_dtype())
    ),
    "its spread holds NaN, inf or a negative value": _replace("rows/spread", np.full((6, 3), np.nan, np.float32)),
    "its spread holds NaN, inf or a negative value ": _replace("rows/spread", np.full((6, 3), -1.0, np.float32)),
    "a row is listed twice in one pair": _replace("rows/row", np.zeros(6, np.uint32)),
    "its pair offsets do not run from 0 up to the number of rows": _replace("pairs/offset", np.array([0, 4, 3])),
    "it names 4 samples but holds no spread": _delete("rows/spread"),
    "pairs/k is not a list of integers": _replace("pairs/k", np.array([0.5, 1.5])),
    "its pairs are not each named once by a frame K >= 0": _replace("pairs/k", np.array([1, 1])),
    "pairs/time_ms is not one value >= 0 per pair": _replace("pairs/time_ms", np.array([1.0, -2.0])),
    "pairs/past_frames is not one value >= 0 per pair": _replace("pairs/past_frames", np.array([1])),
    "damaged file: its schema_version '1' is not a number": _attr("schema_version", "1"),
    "predictions schema version 2 was written by a newer mmflow (this one reads 1); upgrade mmflow": _attr(
        "schema_version", 2
    ),
    "predictions schema version 0 is not supported (this one reads 1); predict again": _attr("schema_version", 0),
    "steps 'ten' is not a count": _attr("steps", "ten"),
    "samples -3 is not a count": _attr("samples", -3),
}


@pytest.mark.parametrize("fault", DAMAGE)
def test_a_damaged_predictions_file_is_refused_naming_its_fault(fault, tmp_path):
    path = _good_file(tmp_path / "p.h5")
    assert Predictions(path).pair("s", 1).spread.shape == (3, 3)  # the file is good before its edit
    with h5py.File(path, "a") as f:
        DAMAGE[fault](f)
    with pytest.raises(PredictionsError) as err:
        Predictions(path)
    message = str(err.value)
    assert message.startswith(f"{path}: ") and fault.strip() in message and "\n" not in message, message


@pytest.mark.slow
def test_eval_takes_steps_prior_and_samples_from_the_file_and_refuses_contradictions(pair_ckpt, shard_dir, tmp_path):
    path = tmp_path / "p.h5"
    _predict(pair_ckpt, shard_dir, path, "--split", "test", "--steps", "2", "--prior", "doppler")

    def eval_of(*options, out=tmp_path / "refused"):
        args = ["eval", "--shards", str(shard_dir), "--predictions", str(path), "--out", str(out)]
        return CliRunner().invoke(dm, [*args, "--baselines", "", *options])

    for option, value, held in (
        ("--steps", "3", "steps 2"),
        ("--prior", "radial_gt", "prior doppler"),
        ("--samples", "4", "samples 1"),
    ):
        r = eval_of(option, value)
        one_line_error(r, f"{option} {value}: {path} was predicted with {held}")
    assert not (tmp_path / "refused").exists()
    r = eval_of("--steps", "2", out=tmp_path / "agreed")  # agreeing with the file is no contradiction
    assert r.exit_code == 0, r.output
    assert "2 steps, prior doppler" in (tmp_path / "agreed" / "table.md").read_text()
    r = eval_of(out=tmp_path / "from_file")
    assert r.exit_code == 0, r.output
    # the file's steps and prior, not eval's defaults
    assert "2 steps, prior doppler" in (tmp_path / "from_file" / "table.md").read_text()


@pytest.mark.slow
def test_predict_refuses_an_output_file_another_run_is_writing(pair_ckpt, shard_dir, tmp_path):
    from mmflow_data.files import OutputFile

    out = tmp_path / "p.h5"
    with OutputFile(out, command="diff-model predict"):
        r = CliRunner().invoke(
            dm, ["predict", "--ckpt", str(pair_ckpt), str(shard_dir), "--out", str(out), "--overwrite"]
        )
        one_line_error(r, f"{out}: being written by diff-model predict (pid ")
    assert not out.exists() and not any(tmp_path.iterdir())  # nothing written, the lock gone with its run
    _predict(pair_ckpt, shard_dir, out, "--split", "test")
