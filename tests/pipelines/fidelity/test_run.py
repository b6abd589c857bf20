"""The fidelity recipe on a tiny benchmark root: every rule is measured, the stored rule's
bound is checked against the truth, and the report re-renders from its results alone."""

import json

from click.testing import CliRunner

from pipelines.fidelity.run import main
from tests.conftest import assert_rerenders

TINY_ROOT = ["--train-subjects", "2", "--test-subjects", "1", "--frames", "4", "--test-frames", "4", "--pairs", "6"]


def test_the_recipe_measures_every_rule_and_rerenders(tmp_path):
    out, pub = tmp_path / "fid", tmp_path / "pub"
    r = CliRunner().invoke(main, ["--out", str(out), "--publish", str(pub), "--quiet", *TINY_ROOT])
    assert r.exit_code == 0, r.output
    res = json.loads((pub / "results.json").read_text())
    dec = res["fidelity_decomposition"]
    assert (dec["flow_rule"], dec["label_rule"]) == ("surface", "surface") and dec["pairs"] == 6
    flows = {k for k in dec["solvers"]["kinematic"]["all"] if k.startswith("flow_")}
    assert flows == {f"flow_{r}" for r in ("surface", "rigid", "rigid_surface_labels", "mesh", "blend")}
    assert set(dec["solvers"]["kinematic"]["label_wrong_share_by_rule"]) == {"surface", "bone"}
    assert dec["solvers"]["kinematic"]["confidence"]["all"]["returns"] > 0
    text = (pub / "report.md").read_text()
    assert "**(the shards')**" in text and "Label rules against the true part" in text
    assert_rerenders(pub / "results.json", pub / "report.md", text)
