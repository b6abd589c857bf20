"""The README's and the docs' results blocks are rendered from the committed results.json alone."""

import json

import pytest
from click.testing import CliRunner

from diff_model.predict.rows import Row, row_label, rows_table
from mmflow_data.errors import UserError
from pipelines import readme as blocks
from pipelines.readme import BEGIN, BLOCKS, README, RESULTS, ROOT, markers, rendered, rendered_files


def test_every_committed_block_is_the_rendered_one():
    assert {rel for rel, _ in BLOCKS} >= {"README.md", "docs/models.md"}
    for path, (old, new) in rendered_files().items():
        assert new == old, f"{path}: run python -m pipelines.readme"


def test_a_number_edited_by_hand_or_a_lost_marker_is_caught():
    readme, res = README.read_text(encoding="utf-8"), json.loads(RESULTS.read_text())
    epe = f"| {res['methods'][row_label(res, 'diff')]['epe3d_mm']:.2f} |"
    assert epe in readme
    edited = readme.replace(epe, "| 1.00 |", 1)
    assert rendered(edited, "results", res) == readme != edited
    with pytest.raises(UserError, match="expected one"):
        rendered(readme.replace(BEGIN, ""), "results", res)
    res["rows"].pop("diff")
    with pytest.raises(UserError, match=r"results.json: no row 'diff'"):
        rendered(readme, "results", res)


def test_the_docs_table_follows_the_results_and_the_check_names_the_stale_file(tmp_path, monkeypatch):
    models = ROOT / "docs" / "models.md"
    res = json.loads(RESULTS.read_text())
    begin, end = markers("temporal")
    text = models.read_text(encoding="utf-8")
    block = text[text.index(begin) : text.index(end)]
    key = row_label(res, "part-track/centred-16/oracle=labels")
    assert f"| {res['methods'][key]['epe3d_mm']:.2f} |" in block
    res["methods"][key]["epe3d_mm"] = 9.87
    assert "| 9.87 |" in rendered(text, "temporal", res, models)
    # the command: --check fails on a stale copy, naming it; a plain run rewrites it
    copy = tmp_path / "repo"
    (copy / "docs").mkdir(parents=True)
    for rel in {rel for rel, _ in BLOCKS}:
        (copy / rel).write_text((ROOT / rel).read_text(encoding="utf-8"))
    for source in {source for source, _ in BLOCKS.values()}:
        (copy / source).parent.mkdir(parents=True, exist_ok=True)
        (copy / source).write_text((ROOT / source).read_text())
    (copy / "docs" / "models.md").write_text(text.replace(block, begin + "\n| stale |\n"))
    monkeypatch.setattr(blocks, "ROOT", copy)
    monkeypatch.setattr(blocks, "README", copy / "README.md")
    r = CliRunner().invoke(blocks.main, ["--check"])
    assert r.exit_code != 0 and "docs/models.md" in r.output and "README.md," not in r.output
    assert CliRunner().invoke(blocks.main, []).exit_code == 0
    assert (copy / "docs" / "models.md").read_text() == text


def test_the_summary_holds_each_trained_models_own_row_and_the_baselines_by_id():
    rows = {
        "DiFF": Row("diff", variant="DiFF"),
        "DiFF-T, causal 8 frames": Row("diff-t", variant="DiFF-T causal", protocol="causal", window_frames=8),
        "its start": Row("diff-t", variant="DiFF-T causal", protocol="causal", window_frames=8, start_only=True),
        "oracle": Row("diff", variant="DiFF", oracle="radial_gt"),
        "doppler": Row("doppler"),
        "nearest": Row("nearest"),
    }
    methods = {label: {"epe3d_mm": 1.0 + i, "acc3d_strict": 99.0} for i, label in enumerate(rows)}
    methods["DiFF"]["vs_truth"] = {"epe3d_mm": 0.5}
    ratio = {"value": 0.4, "ci95": [0.3, 0.5]}
    res = {
        "rows": rows_table(rows),
        "methods": methods,
        "intervals": {"methods": {label: {"ratio_to_prior": ratio} for label in rows if label != "doppler"}},
        "segmentation": {"DiFF-T, causal 8 frames": {"accuracy": 87.25}},
    }
    lines = blocks.summary_block(res)
    body = [line for line in lines[2:]]
    assert [line.split(" | ")[0] for line in body] == ["| `diff`", "| `diff-t-causal`", "| `doppler`"]
    assert "| 1.00 | 0.40 [0.30, 0.50] | 0.50 | – |" in body[0]
    assert body[1].endswith("| 2.00 | 0.40 [0.30, 0.50] | – | 87.2 |")
    assert "| 1 | – | – |" in body[2]


def test_a_study_block_renders_its_rows_after_the_default_and_names_a_missing_run():
    models = ROOT / "docs" / "models.md"
    source = BLOCKS[("docs/models.md", "study-start")][0]
    res = json.loads((ROOT / source).read_text())
    begin, end = markers("study-start")
    text = models.read_text(encoding="utf-8")
    block = text[text.index(begin) : text.index(end)].splitlines()
    assert block[3].startswith("| the default |") and len(block) == 3 + 1 + 4  # markers line, head, rule, rows
    sigma = next(r for r in res["runs"] if r["factor"] == "start noise" and "0.001" in r["setting"])
    sigma["val_epe3d_mm"] = 9.87
    assert "| start noise σ = 0.001 m | 9.87 |" in rendered(text, "study-start", res, models)
    res["runs"].remove(sigma)
    with pytest.raises(UserError, match=r"study_cpu-t-centred.json: the study's results have no run"):
        rendered(text, "study-start", res, models)


def test_the_end_time_block_follows_the_benchmarks_validation_curves():
    models = ROOT / "docs" / "models.md"
    res = json.loads(RESULTS.read_text())
    text = models.read_text(encoding="utf-8")
    name = next(n for n in res["ode_end_times"] if n != "split")
    res["ode_end_times"][name][1]["ratio_to_prior"] = 0.987654
    assert "| 0.988 |" in rendered(text, "end-times", res, models)
    res.pop("ode_end_times")
    with pytest.raises(UserError, match=r"results.json: the results have no end-time curves"):
        rendered(text, "end-times", res, models)
