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
