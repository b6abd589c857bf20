"""MkDocs hooks: the pages that are generated from the code and the committed results, so
that they cannot drift from them. A page asks for a block with an HTML comment
``<!-- mmflow:NAME -->``; ``BLOCKS`` says what each name renders."""

from __future__ import annotations

import contextlib
import io
import json
import re
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "pipelines" / "results"
#: Where the benchmark report's figures go in the site, beside the results page.
FIGURES = "results_figures"


def field_rows(fields: dict) -> list[str]:
    """A Markdown table of schema fields: name, dtype, per-row shape, unit, meaning."""
    rows = ["| dataset | dtype | shape per row | unit | what it holds |", "|---|---|---|---|---|"]
    for name, f in fields.items():
        shape = "(" + ", ".join(map(str, f.shape)) + ")" if f.shape else "scalar"
        rows.append(f"| `{name}` | {f.dtype} | {shape} | {f.units or '–'} | {f.description} |")
    return rows


def schema_tables() -> str:
    """Every dataset a shard can hold, grouped as ``mmflow_data.shards`` defines them."""
    from mmflow_data import shards

    groups = (
        ("Per point, every frame", shards.FRAME_FIELDS),
        ("Per point, where the pair K -> K + 1 was annotated", shards.PAIR_FIELDS),
        ("Per point, optional", shards.OPTIONAL_PAIR_FIELDS),
        ("Per part, per pair", shards.PART_FIELDS),
        (f"The frames table (`{shards.FRAMES_GROUP}/`)", shards.FRAME_TABLE),
    )
    out = [f"Schema version {shards.SCHEMA_VERSION}."]
    for title, fields in groups:
        out += ["", f"### {title}", "", *field_rows(fields)]
    return "\n".join(out) + "\n"


def benchmark_report(figures: dict) -> str:
    """The committed benchmark's report, rendered now from its results.json by its own
    renderer into a scratch folder; its figures are handed to the site through ``figures``."""
    from pipelines.benchmark.render import render_from_results

    res = json.loads((RESULTS / "results.json").read_text())
    scratch = Path(tempfile.mkdtemp(prefix="mmflow-docs-"))
    with contextlib.redirect_stdout(io.StringIO()):  # the renderer also prints its table
        text = render_from_results(scratch, results=res).read_text()
    for png in scratch.glob("*.png"):
        figures[png.name] = png
    return as_section(text)


def as_section(report: str) -> str:
    """A report's Markdown as a section of a docs page: without its title, its headings one
    level down, its figures under FIGURES/."""
    text = re.sub(r"^# .*\n", "", report, count=1)
    text = re.sub(r"^(#+) ", lambda m: "#" + m.group(1) + " ", text, flags=re.M)
    return re.sub(r"\]\(([\w.-]+\.png)\)", rf"]({FIGURES}/\1)", text)


def speed_table() -> str:
    """The committed speed table (``pipelines/results/speed.md``), under the page's title."""
    text = (RESULTS / "speed.md").read_text()
    return re.sub(r"^# .*\n", "", text, count=1).replace("\n## ", "\n### ")


def fsync_cost_table() -> str:
    """What durable writes cost, from the committed ``pipelines/results/fsync_cost/fsync_cost.json``."""
    from mmflow_data.markdown import table

    res = json.loads((RESULTS / "fsync_cost" / "fsync_cost.json").read_text())
    prep, fit = res["prepare"], res["train"]
    labels = {
        "prepare": f"`mmflow prepare`, {prep['sequences']} sequences of {prep['frames']} frames",
        "train": f"`diff-model train`, config {fit['config']}, {fit['epochs']} epochs",
    }

    def spread(seconds: list[float]) -> str:
        return f"{min(seconds):.2f}–{max(seconds):.2f}"

    rows = [
        [
            label,
            f"{res[key]['fsync_s']:.2f} ({spread(res[key]['runs']['fsync'])})",
            f"{res[key]['no_fsync_s']:.2f} ({spread(res[key]['runs']['no_fsync'])})",
            f"{res[key]['ratio']:.2f}×",
        ]
        for key, label in labels.items()
    ]
    body = table(["run", "with fsync: median (range), s", "without, s", "ratio of medians"], rows)
    runs = len(res["prepare"]["runs"]["fsync"])
    note = f"{runs} alternating runs each, after one untimed run, on {res['machine']}."
    return "\n".join([*body, "", note]) + "\n"


BLOCKS = {"schema-tables": schema_tables, "speed-table": speed_table, "fsync-cost": fsync_cost_table}
_rendered: dict[str, str] = {}


def render_blocks(markdown: str, rendered: dict[str, str] | None = None) -> str:
    """``markdown`` with every ``<!-- mmflow:NAME -->`` replaced by its block (from
    ``rendered`` where it holds the name, else rendered now)."""
    rendered = _rendered if rendered is None else rendered

    def block(m):
        name = m.group(1)
        if name in rendered:
            return rendered[name]
        if name not in BLOCKS:
            raise KeyError(f"unknown generated block {name!r} (known: benchmark-report, {', '.join(BLOCKS)})")
        return BLOCKS[name]()

    return re.sub(r"<!-- mmflow:([\w-]+) -->", block, markdown)


def on_files(files, config):
    """Render the benchmark report once and add its figures to the site's files, so that
    the results page's image links resolve (``mkdocs build --strict`` checks them)."""
    from mkdocs.structure.files import File

    figures: dict[str, Path] = {}
    _rendered["benchmark-report"] = benchmark_report(figures)
    for name, src in sorted(figures.items()):
        files.append(File.generated(config, f"{FIGURES}/{name}", abs_src_path=str(src)))
    return files


def on_page_markdown(markdown, page, config, files):
    return render_blocks(markdown)
