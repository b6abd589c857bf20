"""The speed benchmark's tables: speed.md and speed.json from the rows."""

from __future__ import annotations

from pathlib import Path

from mmflow_data.files import atomic_write
from mmflow_data.markdown import table
from pipelines.report_blocks import write_json


def _fmt(v, spec=".2f"):
    return "–" if v is None else format(v, spec)


def ratio_text(r: dict) -> str:
    """A row's ratio with its interquartile range over interleaved repeats, where it has one."""
    if r.get("ratio") is None:
        return "–"
    spread = r.get("ratio_spread")
    return f"{r['ratio']:.2f}" + (f" [{spread[0]:.2f}, {spread[1]:.2f}]" if spread else "")


def write_table(
    rows: list[dict], info: dict, out_dir: Path, command: str, stem: str = "speed", profile: list[dict] = ()
) -> Path:
    """OUT/STEM.md and STEM.json of the timed rows, and of the training-step profile."""
    lines = [
        "# Speed benchmark",
        "",
        f"Command: `{command}`",
        "",
        f"Machine: {info['machine']}; {info['processor']}; device {info['device']}; torch {info['torch']}; "
        f"commit {info['git_commit']}; {info.get('pinned', 'settings not pinned')}. Medians of several runs after "
        "a warm-up; the two sides of every ratio run in turn, repeat by repeat, and the ratio is the median of "
        "the per-repeat ratios with their interquartile range in brackets.",
        "",
    ]
    body = []
    for r in rows:
        rate = r.get("samples_per_s") or r.get("pairs_per_s") or r.get("frames_per_s")
        unit = next((f" {u}/s" for u in ("samples", "pairs", "frames") if f"{u}_per_s" in r), "")
        body.append(
            [r["what"], _fmt(r.get("median_ms")), _fmt(rate, ".1f") + unit if rate else "–", r.get("against", "")]
            + [_fmt(r.get("against_ms")), ratio_text(r), r.get("target", "") or r.get("note", "")]
        )
    lines += table(["what", "median (ms)", "rate", "against", "against (ms)", "ratio [IQR]", "target / note"], body)
    if profile:
        lines += [
            "",
            "## Where a training step's time goes",
            "",
            "Each part forward and backward, timed apart and interleaved with the whole step (random batches; "
            "'rest' is the whole step less its timed parts; the batch assembly runs before a step, outside it).",
            "",
        ]
        lines += table(
            ["config", "part", "median (ms)", "share of the step"],
            [[p["config"], p["part"], f"{p['median_ms']:.1f}", f"{100 * p['share_of_step']:.0f} %"] for p in profile],
        )
    md = atomic_write(out_dir / f"{stem}.md", "\n".join(lines) + "\n")
    write_json(out_dir / f"{stem}.json", {"machine": info, "command": command, "rows": rows, "profile": list(profile)})
    return md
