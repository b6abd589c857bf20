"""The correction recipe on a tiny trained run: every test pair pooled, the report re-rendered
from its results alone, and its outputs guarded."""

import json

import pytest
from click.testing import CliRunner

from diff_model.cli import main as dm
from pipelines.correction.run import main
from tests.conftest import assert_rerenders


@pytest.fixture(scope="module")
def tiny_run(shard_dir, tmp_path_factory):
    run = tmp_path_factory.mktemp("correction") / "run"
    train = ["train", "--shards", str(shard_dir), "--config", "tiny-t-causal", "--out", str(run), "--epochs", "1"]
    r = CliRunner().invoke(dm, train)
    assert r.exit_code == 0, r.output
    return run


def test_a_run_is_pooled_over_every_pair_and_its_report_rerenders(shard_dir, tiny_run, tmp_path):
    out, pub = tmp_path / "out", tmp_path / "pub"
    args = ["--shards", str(shard_dir), "--split", "test", "--run", f"tiny={tiny_run}", "--quiet"]
    r = CliRunner().invoke(main, [*args, "--out", str(out), "--publish", str(pub)])
    assert r.exit_code == 0, r.output
    res = json.loads((pub / "results.json").read_text())
    c = res["corrections"]["tiny"]
    assert c["pairs"] > 3 and c["end_time"] == 1.0 and f"--run tiny={tiny_run}" in res["command"]
    assert c["epe3d_start_mm"] > 0 and c["epe3d_end_mm"] > 0 and 0 <= c["radial_share"] <= 1
    assert c["alpha"] == pytest.approx(
        c["alpha_radial"] * c["radial_share"] + c["alpha_tangential"] * (1 - c["radial_share"])
    )
    text = (pub / "report.md").read_text()
    assert "| tiny |" in text and "alpha / size is the cosine" in text
    assert_rerenders(pub / "results.json", pub / "report.md", text)
    again = CliRunner().invoke(main, [*args, "--out", str(out)])
    assert again.exit_code != 0 and "--overwrite" in again.output and "Traceback" not in again.output
    assert CliRunner().invoke(main, [*args, "--out", str(out), "--overwrite"]).exit_code == 0


def test_an_output_inside_an_input_or_a_bad_run_is_refused_in_one_line(shard_dir, tiny_run, tmp_path):
    base = ["--shards", str(shard_dir), "--split", "test", "--quiet"]
    (tmp_path / "empty").mkdir()
    for extra, words in (
        (["--run", f"tiny={tiny_run}", "--out", str(tiny_run / "correction")], "inside the input"),
        (["--run", str(tiny_run), "--out", str(tmp_path / "a")], "expected NAME=RUN"),
        (["--run", f"x={tmp_path / 'empty'}", "--out", str(tmp_path / "b")], "checkpoint"),
    ):
        r = CliRunner().invoke(main, [*base, *extra])
        assert r.exit_code != 0 and words in r.output and "Traceback" not in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1
