"""The blocks of the README and the docs that quote the committed benchmark, rendered
from its results.json alone: every number in them comes from there, and a test holds the
committed files to it. A block sits between the lines ``markers(name)`` returns.

    python -m pipelines.readme            # rewrite every block
    python -m pipelines.readme --check    # exit 1 when a committed block is not the rendered one
"""

from __future__ import annotations

import json
from collections.abc import Callable
from functools import partial
from pathlib import Path

import click

from diff_model.evaluation.intervals import paired_against
from diff_model.predict.rows import Row, row_label
from mmflow_data.errors import GuardedCommand, UserError
from mmflow_data.files import atomic_write
from mmflow_data.markdown import table
from pipelines.benchmark.render_temporal import end_time_table, twin_table
from pipelines.correction.render import correction_table
from pipelines.report_blocks import ci, results_from_columns
from pipelines.study.render import conclusion, default_row, ratio_text, summarise

ROOT = Path(__file__).resolve().parents[1]
README, RESULTS = ROOT / "README.md", ROOT / "pipelines" / "results" / "results.json"


def markers(name: str) -> tuple[str, str]:
    """The lines that enclose the rendered block ``name`` in its file."""
    return f"<!-- {name}:begin (python -m pipelines.readme) -->", f"<!-- {name}:end -->"


BEGIN, END = markers("results")
#: The README's rows: (results.json row id, the label the README gives it, whether its ratio is a headline).
README_ROWS = (
    (
        "diff-t-causal-24-epochs-learned-track",
        "DiFF-T, causal 8 frames, learned track, 24 epochs (online: frames up to K + 1)",
        True,
    ),
    (
        "diff-t-centred-16-frames-learned-track",
        "DiFF-T, centred 16 frames, learned track (offline: waits 7 frames, 233 ms)",
        True,
    ),
    ("diff-t-centred-16-frames-learned-track/start", "its learned part track alone (no flow network)", False),
    ("diff-t-causal-24-epochs", "DiFF-T, causal 8 frames, hand-built track, 24 epochs", False),
    ("diff-t-centred-16-frames", "DiFF-T, centred 16 frames, hand-built track", False),
    ("diff-t-centred", "DiFF-T, centred 10 frames, hand-built track (offline: waits 4 frames, 133 ms)", False),
    ("diff", "DiFF (two frames, the paper's model)", False),
    ("doppler", "measured Doppler prior", False),
    ("zero", "zero flow", False),
)


def row_key(res: dict, row_id: str) -> str:
    """The key under which results.json keeps the row ``row_id`` (its display label,
    ``diff_model.predict.rows.row_label``); a UserError when it has no such row."""
    try:
        return row_label(res, row_id)
    except KeyError as err:
        raise UserError(err.args[0]) from None


def ratio_words(res: dict, key: str) -> str:
    """A row's ratio to the measured Doppler prior with its paired interval ('1' for the prior itself)."""
    ratio = res["intervals"]["methods"].get(key, {}).get("ratio_to_prior")
    return ci(ratio) if ratio else "1"


def truth_words(method: dict) -> str:
    """A row's EPE3D against the synthetic true motion (mm; '–' for a row scored without it)."""
    return f"{method['vs_truth']['epe3d_mm']:.2f}" if "vs_truth" in method else "–"


def results_block(res: dict) -> list[str]:
    """The README's results block from a benchmark's results.json content."""
    iv, methods, seg = res["intervals"], res["methods"], res.get("segmentation") or {}
    rows = []
    for row_id, label, headline in README_ROWS:
        key = row_key(res, row_id)
        words = ratio_words(res, key)
        labels = f"{seg[key]['accuracy']:.0f}" if key in seg else "–"
        m = methods[key]
        ratio = f"**{words}**" if headline else words
        rows.append([label, f"{m['epe3d_mm']:.2f}", ratio, truth_words(m), f"{m['acc3d_strict']:.2f}", labels])
    heads = ["model", "EPE3D (mm)", "÷ Doppler prior", "EPE3D vs true motion (mm)", "Acc3D Strict (%)"]
    return [
        f"On synthetic mmBody with a calibrated radar model ({iv['subjects']} unseen test subjects; every row "
        f"scored on the same {iv['pairs']} pairs; paired {iv['level'] * 100:.0f} % intervals over the test "
        "subjects; the measured Doppler prior at test time):",
        "",
        *table([*heads, "part labels right (%)"], rows),
    ]


#: The methods of docs/models.md's temporal table: the temporal models and every per-part estimate
#: (their starts, tracks and oracles), beside the two-frame DiFF's own row.
TEMPORAL_METHODS = ("diff-t", "part-track", "rigid-part-track", "part-mean-track", "part-mean-flow")


def models_temporal_block(res: dict) -> list[str]:
    """docs/models.md's table of the temporal models, their track starts and oracle rows, by row id."""
    methods, rows = res["methods"], []
    for row_id, row in res["rows"].items():
        if row["method"] in TEMPORAL_METHODS or row_id == "diff":
            m = methods[row["label"]]
            rows.append(
                [f"`{row_id}`", f"{m['epe3d_mm']:.2f}", ratio_words(res, row["label"]), f"{m['acc3d_strict']:.2f}"]
            )
    prior, iv = methods[row_key(res, "doppler")]["acc3d_strict"], res["intervals"]
    return [
        f"{iv['subjects']} test subjects, {iv['pairs']} pairs, the same for every row; ratios to the measured Doppler "
        f"prior with paired {iv['level'] * 100:.0f} % intervals over the test subjects:",
        "",
        *table(["row id", "EPE3D (mm)", "÷ prior", f"Acc3D Strict (prior {prior:.2f})"], rows),
    ]


#: The methods of docs/results.md's summary: every trained model's own row, and these untrained rows.
SUMMARY_METHODS, SUMMARY_BASELINES = ("diff", "diff-t", "flot"), ("doppler", "zero")


def summary_block(res: dict) -> list[str]:
    """docs/results.md's summary: every row of a trained model (no oracle, not its start alone)
    and the untrained baselines, in results.json's order, each with its error against the
    annotation and the true motion, its ratio to the prior and its part labels."""
    methods, seg = res["methods"], res.get("segmentation") or {}
    rows = []
    for row_id, row in res["rows"].items():
        own = row["method"] in SUMMARY_METHODS and not row["oracle"] and not row["start_only"]
        if not own and row_id not in SUMMARY_BASELINES:
            continue
        key, m = row["label"], methods[row["label"]]
        labels = f"{seg[key]['accuracy']:.1f}" if key in seg else "–"
        rows.append([f"`{row_id}`", key, f"{m['epe3d_mm']:.2f}", ratio_words(res, key), truth_words(m), labels])
    heads = ["row id", "label", "EPE3D (mm)", "÷ Doppler prior [paired 95 %]", "vs true motion (mm)", "labels (%)"]
    return table(heads, rows)


def temporal_pairs_block(res: dict) -> list[str]:
    """docs/models.md's paired ratios: every temporal model's own row (no oracle) against the
    two-frame DiFF and against its own track start, EPE3D ratios with their paired intervals
    over the test subjects (from results.json's per-pair columns)."""
    per_sample = {name: r["per_sample"] for name, r in results_from_columns(res).items()}
    diff = row_key(res, "diff")
    rows = []
    for row_id, row in res["rows"].items():
        if row["method"] != "diff-t" or row["oracle"] or row["start_only"]:
            continue
        fields = {k: v for k, v in row.items() if k != "label"}
        start = row_key(res, Row(**{**fields, "end_time": 1.0, "start_only": True}).id)
        for other, words in ((diff, "the two-frame DiFF"), (start, "its own track start")):
            r = paired_against(per_sample, row["label"], other, ratio=True)
            rows.append([f"`{row_id}`", words, ci(r)])
    return table(["model (row id)", "against", "EPE3D ratio [paired 95 %]"], rows)


def end_times_block(res: dict) -> list[str]:
    """docs/models.md's end-time table: each temporal model of the benchmark on its validation
    subjects, its sampler stopped at each end time, as ratios to the measured Doppler prior."""
    curves = res.get("ode_end_times") or {}
    if len(curves) < 2:
        raise UserError("the results have no end-time curves (ode_end_times)")
    return end_time_table(curves)


def correction_block(res: dict) -> list[str]:
    """docs/models.md's correction table: what each trained temporal run's flow network does to its
    own track start (``python -m pipelines.correction``), one row per run."""
    return correction_table(res["corrections"])


def study_end_time_block(res: dict) -> list[str]:
    """A temporal study's settings (its study JSON): validation EPE3D at each config's own
    end time, its ratio to the prior with the paired interval, the part labels, and the
    ratio with the sampler stopped at t = 0 (the track start), 0.25 and 1 (mean over seeds)."""
    summary = summarise(res["runs"])
    rows = []
    for (_, setting), v in summary.items():
        ends = v.get("end_times", {})
        stops = [f"{ends[t]:.3f}" if t in ends else "–" for t in (0.0, 0.25, 1.0)]
        over = f"{ends[1.0] / ends[0.0]:.3f}" if 0.0 in ends and 1.0 in ends else "–"
        labels = f"{v['seg']:.1f} %" if "seg" in v else "–"
        rows.append([setting, f"{v['epe']:.2f}", ratio_text(v), labels, *stops, over])
    heads = ["setting", "EPE3D (mm)", "÷ prior", "labels right", "start ÷ prior", "t = 0.25", "t = 1", "t = 1 ÷ start"]
    return table(heads, rows)


def study_rows_block(res: dict, rows: tuple[tuple[str, str, str], ...]) -> list[str]:
    """The rows ``rows`` ((factor, setting, the label the docs give it)) of a study's JSON,
    after its default: EPE3D (mean over seeds), the ratio to the prior with its paired interval,
    the part labels and the study's own conclusion against the default (``pipelines.study.render``)."""
    summary = summarise(res["runs"])
    default = default_row(summary)
    missing = [f"{factor}: {setting}" for factor, setting, _ in rows if (factor, setting) not in summary]
    if missing:
        raise UserError(f"the study's results have no run {missing}")
    chosen = [("default", "the default", default)] + [(f, label, summary[(f, s)]) for f, s, label in rows]
    body = [
        [
            label,
            f"{v['epe']:.2f}",
            ratio_text(v),
            f"{v['seg']:.1f} %" if "seg" in v else "–",
            "the default" if factor == "default" else conclusion(v, default),
        ]
        for factor, label, v in chosen
    ]
    return table(["setting", "EPE3D (mm)", "÷ prior", "points given their part", "against the default"], body)


def trained_end_time_block(res: dict) -> list[str]:
    """The trained runs of the part-track recipe (``python -m pipelines.tracks --run``):
    each one's ratio to the prior with its sampler stopped at each end time (t = 0: its
    track start alone), and its end (t = 1) over its start with its paired interval."""
    curves = {name: curve for name, curve in res["run_end_times"].items() if name != "split"}
    times = [c["end_time"] for c in next(iter(curves.values()))]
    rows = [
        [name, *(f"{c['ratio_to_prior']:.3f}" for c in curve), ci(curve[-1]["over_start"])]
        for name, curve in curves.items()
    ]
    ends = [f"t = {t:g}" + (" (its start)" if t == 0 else "") for t in times]
    heads = ["run", *ends, "t = 1 ÷ its start [paired 95 %]"]
    return table(heads, rows)


#: Every rendered block: (its file under the repository, its name) -> (the results file under the repository it
#: quotes, its renderer: that file's content -> the block's lines).
BENCHMARK, ARCHIVE = "pipelines/results/results.json", "pipelines/results/archive"
#: The part-track recipe's twin runs: the multi-frame cost volume (two seeds) and the per-part start noise, each
#: beside its twin.
TRACKS_TWINS = "pipelines/results/tracks_multi_frame_cost/results.json"
#: docs/models.md's temporal-study tables: block name -> (the study's folder under the archive, its rows as
#: (factor, setting, the label the docs give it), ``study_rows_block``).
STUDY_TABLES = {
    "study-components": (
        "temporal",
        (
            ("track start", "no track start (lambda 0)", "no track start (λ = 0)"),
            ("segmentation loss", "no segmentation loss (weight 0)", "no segmentation loss (weight 0)"),
            ("multi-frame cost volume", "multi-frame cost volume on", "multi-frame cost volume on"),
        ),
    ),
    "study-labels": (
        "temporal_study",
        (
            ("segmentation loss", "weight 1e-3 (100x the default)", "segmentation weight 1e-3 (100× the default)"),
            ("segmentation head", "head with a 64-channel hidden layer", "a 64-channel hidden layer in the head"),
            ("segmentation head", "64-channel head and weight 1e-4", "that head with weight 1e-4"),
            ("run batches", "run batches (runs of consecutive pairs)", "run batches (runs of consecutive pairs)"),
            *(
                ("ODE steps", f"{n} ODE step{'s' * (n > 1)} (the default's weights)", f"{n} ODE step{'s' * (n > 1)}")
                for n in (1, 2, 4)
            ),
        ),
    ),
    "study-window": (
        "temporal_study_wide_head",
        (
            (
                "segmentation head",
                "window evidence (the other frames' nearest returns)",
                "window evidence for the head",
            ),
            ("data: subjects", "128 subjects x 33 frames", "128 train subjects × 33 frames"),
            ("data: subjects", "256 subjects x 33 frames", "256 train subjects × 33 frames"),
        ),
    ),
    "study-start": (
        "temporal_study_start",
        (
            ("track condition", "track start in the condition", "the noise-free track start in the condition"),
            *(
                ("start noise", f"start noise sigma {m} m (the default 0.01)", f"start noise σ = {m} m")
                for m in ("0.02", "0.003", "0.001")
            ),
        ),
    ),
}
BLOCKS: dict[tuple[str, str], tuple[str, Callable[[dict], list[str]]]] = {
    ("README.md", "results"): (BENCHMARK, results_block),
    ("docs/models.md", "temporal"): (BENCHMARK, models_temporal_block),
    ("docs/models.md", "temporal-pairs"): (BENCHMARK, temporal_pairs_block),
    ("docs/models.md", "end-times"): (BENCHMARK, end_times_block),
    ("docs/models.md", "correction"): ("pipelines/results/correction/results.json", correction_block),
    ("docs/results.md", "summary"): (BENCHMARK, summary_block),
    ("docs/models.md", "tracks-runs"): ("pipelines/results/tracks/results.json", trained_end_time_block),
    ("docs/models.md", "twin-runs"): (TRACKS_TWINS, trained_end_time_block),
    ("docs/models.md", "twins"): (TRACKS_TWINS, lambda res: twin_table(res["run_twins"])),
    ("docs/models.md", "study-track"): (
        "pipelines/results/temporal_study_track/study_cpu-t-centred-16.json",
        study_end_time_block,
    ),
    **{
        ("docs/models.md", name): (f"{ARCHIVE}/{folder}/study_cpu-t-centred.json", partial(study_rows_block, rows=rows))
        for name, (folder, rows) in STUDY_TABLES.items()
    },
}


def rendered(text: str, name: str, res: dict, path: Path = README) -> str:
    """``text``, the file at ``path``, with its block ``name`` rendered from ``res``."""
    begin, end = markers(name)
    if text.count(begin) != 1 or text.count(end) != 1 or text.index(begin) > text.index(end):
        raise UserError(f"{path}: expected one '{begin}' line before one '{end}' line")
    head, rest = text.split(begin)
    source, render = BLOCKS[(str(path.relative_to(ROOT)), name)]
    try:
        lines = render(res)
    except UserError as err:
        raise UserError(f"{source}: {err} (the block {name!r} of {path.name})") from None
    return head + "\n".join([begin, *lines, end]) + rest.split(end, 1)[1]


def rendered_files(sources: dict[str, dict] | None = None) -> dict[Path, tuple[str, str]]:
    """path -> (its committed text, its text with every block rendered from its results
    file); ``sources``: results contents by their path under the repository, instead of
    reading them."""
    sources = dict(sources or {})
    out: dict[Path, tuple[str, str]] = {}
    for (rel, name), (source, _) in BLOCKS.items():
        if source not in sources:
            sources[source] = json.loads((ROOT / source).read_text())
        path = ROOT / rel
        old = out[path][0] if path in out else path.read_text(encoding="utf-8")
        new = out[path][1] if path in out else old
        out[path] = (old, rendered(new, name, sources[source], path))
    return out


@click.command(cls=GuardedCommand)
@click.option("--check", is_flag=True, help="Only compare: exit 1 when a committed block is not the rendered one.")
def main(check: bool) -> None:
    """Render the README's and the docs' results blocks from the committed results files."""
    files = rendered_files()
    stale = [path for path, (old, new) in files.items() if old != new]
    if check:
        if stale:
            names = ", ".join(str(p.relative_to(ROOT)) for p in stale)
            raise UserError(
                f"{names}: a results block is not the one its results file renders; run python -m pipelines.readme"
            )
        click.echo("every results block is the rendered one")
        return
    for path in stale:
        atomic_write(path, files[path][1])
    click.echo(f"results blocks rendered ({len(stale)} files changed)")


if __name__ == "__main__":
    main()
