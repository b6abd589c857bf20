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


def test_trained_runs_are_scored_at_each_end_time_beside_their_twins_and_a_bad_argument_is_one_line(tmp_path):
    from diff_model.cli import main as dm

    out = tmp_path / "tracks"
    args = ["--out", str(out), "--quiet", "--flow", "rigid", "--labels", "bone", *TINY_ROOT]
    assert CliRunner().invoke(main, args).exit_code == 0
    run, twin = tmp_path / "run", tmp_path / "twin"
    for folder, seed in ((run, "0"), (twin, "1")):
        train = ["train", "--shards", str(out / "shards"), "--config", "tiny-t-causal", "--out", str(folder)]
        assert CliRunner().invoke(dm, [*train, "--epochs", "1", "--seed", seed]).exit_code == 0
    runs = ["--run", f"tiny={run}", "--run", f"other={twin}"]
    r = CliRunner().invoke(main, [*args, *runs, "--twin", "tiny=other"])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "results.json").read_text())
    curve, other = res["run_end_times"]["tiny"], res["run_end_times"]["other"]
    assert [c["end_time"] for c in curve] == [0.0, 0.25, 0.5, 0.75, 1.0] and f"--run tiny={run}" in res["command"]
    (pair,) = res["run_twins"]
    assert pair["run"] == "tiny" and pair["twin"] == "other" and "--twin tiny=other" in res["command"]
    for key, i in (("start", 0), ("end", -1)):
        assert abs(pair[key]["value"] - curve[i]["epe3d_mm"] / other[i]["epe3d_mm"]) < 1e-9
        low, high = pair[key]["ci95"]  # one validation subject here: the interval is the value itself
        assert low - 1e-9 <= pair[key]["value"] <= high + 1e-9
    assert curve[0]["epe3d_mm"] != other[0]["epe3d_mm"]  # two seeds: two models, so the ratio says something
    text = (out / "report.md").read_text()
    assert "### Where the sampler stops (ODE end time)" in text and "named by its `--run` argument" in text
    assert "### Each run over its twin" in text and "| tiny | other |" in text
    assert_rerenders(out / "results.json", out / "report.md", text)
    for flag, bad, words in (
        ("--run", str(run), "expected NAME=RUN"),
        ("--run", f"x={tmp_path}", "checkpoint"),
        ("--twin", "tiny=nothing", "expected RUN=TWIN"),
        ("--twin", "tiny=tiny", "expected RUN=TWIN"),
    ):
        r = CliRunner().invoke(main, [*args, *runs, flag, bad])
        assert r.exit_code != 0 and words in r.output and "Traceback" not in r.output
