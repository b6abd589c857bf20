"""The part-track recipe on a tiny benchmark root: both probes on the same validation
pairs, the report re-rendered from its results alone."""

import json

from click.testing import CliRunner

from pipelines.benchmark.plan import CAUSAL_LENGTHS, RIGID_RIDGES_M2
from pipelines.tracks.run import main
from tests.conftest import assert_rerenders

TINY_ROOT = ["--train-subjects", "1", "--test-subjects", "1", "--frames", "4", "--test-frames", "12"]


def test_the_recipe_scores_every_window_and_ridge_on_the_validation_pairs_and_rerenders(tmp_path):
    out, pub = tmp_path / "tracks", tmp_path / "pub"
    args = ["--out", str(out), "--publish", str(pub), "--quiet", "--flow", "rigid", "--labels", "bone", *TINY_ROOT]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    res = json.loads((pub / "results.json").read_text())
    windows, rigid = res["track_windows"], res["rigid_track"]
    assert windows["split"] == rigid["split"] == "val" and windows["pairs"] == rigid["pairs"] == 11
    assert [w["frames"] for w in windows["causal"]] == list(CAUSAL_LENGTHS)
    assert [r["ridge_m2"] for r in rigid["causal"]["ridges"]] == list(RIGID_RIDGES_M2)
    assert res["tracks_of"]["label_rule"] == "bone" and "--flow rigid --labels bone" in res["command"]
    text = (pub / "report.md").read_text()
    assert "### Each part's rotation from the Doppler (oracle labels)" in text and "flow rigid, labels bone" in text
    assert_rerenders(pub / "results.json", pub / "report.md", text)


def test_trained_runs_are_scored_at_each_end_time_and_a_bad_run_argument_is_one_line(tmp_path):
    from diff_model.cli import main as dm

    out = tmp_path / "tracks"
    args = ["--out", str(out), "--quiet", "--flow", "rigid", "--labels", "bone", *TINY_ROOT]
    assert CliRunner().invoke(main, args).exit_code == 0
    run = tmp_path / "run"
    train = ["train", "--shards", str(out / "shards"), "--config", "tiny-t-causal", "--out", str(run), "--epochs", "1"]
    assert CliRunner().invoke(dm, train).exit_code == 0
    r = CliRunner().invoke(main, [*args, "--run", f"tiny={run}"])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "results.json").read_text())
    curve = res["run_end_times"]["tiny"]
    assert [c["end_time"] for c in curve] == [0.0, 0.25, 0.5, 0.75, 1.0] and f"--run tiny={run}" in res["command"]
    text = (out / "report.md").read_text()
    assert "### Where the sampler stops (ODE end time)" in text and "named by its `--run` argument" in text
    assert_rerenders(out / "results.json", out / "report.md", text)
    for bad, words in ((str(run), "expected NAME=RUN"), (f"x={tmp_path}", "checkpoint")):
        r = CliRunner().invoke(main, [*args, "--run", bad])
        assert r.exit_code != 0 and words in r.output and "Traceback" not in r.output
