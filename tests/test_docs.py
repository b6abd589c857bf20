"""The documentation: the runnable blocks of the README and the getting-started page run,
and the generated pages (schema, results, commands) follow their sources."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import click
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "docs"))
import hooks  # noqa: E402  (the docs' own hook module, not a package)

RUNNABLE = re.compile(r"<!-- runnable -->\s*```bash\n(.*?)```", re.S)


def runnable_blocks(path: Path) -> list[str]:
    return RUNNABLE.findall(path.read_text())


def test_the_readme_and_the_getting_started_page_mark_their_runnable_blocks():
    for page in (REPO / "README.md", REPO / "docs" / "getting-started.md"):
        assert runnable_blocks(page), f"{page.name}: no block marked <!-- runnable -->"


@pytest.mark.slow
def test_every_runnable_block_runs(tmp_path):
    blocks = sorted({b for p in (REPO / "README.md", REPO / "docs" / "getting-started.md") for b in runnable_blocks(p)})
    for i, block in enumerate(blocks):
        folder = tmp_path / f"block{i}"
        folder.mkdir()
        r = subprocess.run(
            ["bash", "-euo", "pipefail", "-c", block], cwd=folder, capture_output=True, text=True, timeout=600
        )
        assert r.returncode == 0, f"block {i} failed:\n{block}\n{r.stdout[-1500:]}\n{r.stderr[-1500:]}"


def test_the_schema_page_follows_the_schema(monkeypatch):
    from mmflow_data import shards

    assert all(f"`{name}`" in hooks.schema_tables() for name in shards.ALL_FIELDS)
    extra = {**shards.FRAME_FIELDS, "doc_test_field": shards.Field("float32", (2,), "m", "a field of this test")}
    monkeypatch.setattr(shards, "FRAME_FIELDS", extra)
    assert "| `doc_test_field` | float32 | (2) | m | a field of this test |" in hooks.schema_tables()


def test_the_results_page_is_rendered_from_the_committed_results(tmp_path, monkeypatch):
    shutil.copytree(hooks.RESULTS, tmp_path / "results", ignore=shutil.ignore_patterns("*.png"))
    figures = {}
    text = hooks.benchmark_report(figures)
    assert text == hooks.as_section((hooks.RESULTS / "report.md").read_text())  # the committed report, rebuilt
    assert set(figures) and all(f"]({hooks.FIGURES}/{name})" in text for name in figures)
    res = json.loads((tmp_path / "results" / "results.json").read_text())
    res["command"] = "python -m pipelines.benchmark --a-command-of-this-test"
    (tmp_path / "results" / "results.json").write_text(json.dumps(res))
    monkeypatch.setattr(hooks, "RESULTS", tmp_path / "results")
    assert "--a-command-of-this-test" in hooks.benchmark_report({})


def test_the_command_reference_follows_the_click_commands(monkeypatch):
    from mkdocs_click._docs import make_command_docs

    from mmflow_data.cli import main as mm

    page = (REPO / "docs" / "commands.md").read_text()
    assert ":module: mmflow_data.cli" in page and ":module: diff_model.cli" in page

    def reference() -> str:
        return "\n".join(make_command_docs(prog_name="mmflow", command=mm, depth=1, style="table"))

    assert all(f"mmflow {name}" in reference() for name in mm.commands)
    view = mm.commands["view"]
    monkeypatch.setattr(view, "params", [*view.params, click.Option(["--an-option-of-this-test"], help="x")])
    assert "--an-option-of-this-test" in reference()
