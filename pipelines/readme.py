"""The README's results block, rendered from the committed benchmark's results.json alone:
every number of it comes from there, and a test holds the committed README to it.

    python -m pipelines.readme            # rewrite the block between the markers
    python -m pipelines.readme --check    # exit 1 when the README's block is not the rendered one
"""

from __future__ import annotations

import json
from pathlib import Path

import click

from mmflow_data.errors import GuardedCommand, UserError
from mmflow_data.files import atomic_write
from mmflow_data.markdown import table

ROOT = Path(__file__).resolve().parents[1]
README, RESULTS = ROOT / "README.md", ROOT / "pipelines" / "results" / "results.json"
#: The lines that enclose the rendered block in README.md.
BEGIN, END = "<!-- results:begin (python -m pipelines.readme) -->", "<!-- results:end -->"
#: The README's rows: (results.json method, the label the README gives it, whether its ratio is a headline).
CENTRED_16 = "centred 16 frames (uses 7 future frames, 233 ms)"
README_ROWS = (
    ("DiFF-T, causal 8 frames, 24 epochs", "DiFF-T, causal 8 frames, 24 epochs (online: frames up to K + 1)", True),
    (
        f"DiFF-T, {CENTRED_16}, ODE to t = 0.25",
        "DiFF-T, centred 16 frames, sampler stopped at t = 0.25 (offline: waits 7 frames, 233 ms)",
        True,
    ),
    (f"DiFF-T, {CENTRED_16}", "the same model run to t = 1 (the paper's sampler)", False),
    (
        f"part track with predicted labels (no flow network), {CENTRED_16}",
        "its part track alone (no flow network)",
        False,
    ),
    (
        "DiFF-T, centred 10 frames (uses 4 future frames, 133 ms)",
        "DiFF-T, centred 10 frames (offline: waits 4 frames, 133 ms)",
        False,
    ),
    ("DiFF", "DiFF (two frames, the paper's model)", False),
    ("doppler", "measured Doppler prior", False),
    ("zero", "zero flow", False),
)


def results_block(res: dict) -> str:
    """The README's results block (between BEGIN and END) from a benchmark's results.json content."""
    iv, methods, seg = res["intervals"], res["methods"], res.get("segmentation") or {}
    missing = [key for key, _, _ in README_ROWS if key not in methods]
    if missing:
        raise UserError(f"{RESULTS}: the README's rows {missing} are not in the benchmark's results")
    rows = []
    for key, label, headline in README_ROWS:
        ratio = iv["methods"].get(key, {}).get("ratio_to_prior")
        words = f"{ratio['value']:.2f} [{ratio['ci95'][0]:.2f}, {ratio['ci95'][1]:.2f}]" if ratio else "1"
        labels = f"{seg[key]['accuracy']:.0f}" if key in seg else "–"
        m = methods[key]
        rows.append(
            [label, f"{m['epe3d_mm']:.2f}", f"**{words}**" if headline else words, f"{m['acc3d_strict']:.2f}", labels]
        )
    return "\n".join(
        [
            BEGIN,
            f"On synthetic mmBody with a calibrated radar model ({iv['subjects']} unseen test subjects; every row "
            f"scored on the same {iv['pairs']} pairs; paired {iv['level'] * 100:.0f} % intervals over the test "
            "subjects; the measured Doppler prior at test time):",
            "",
            *table(["model", "EPE3D (mm)", "÷ Doppler prior", "Acc3D Strict (%)", "part labels right (%)"], rows),
            END,
        ]
    )


def rendered_readme(readme: str, res: dict) -> str:
    """``readme`` with its block between the markers rendered from ``res``."""
    if readme.count(BEGIN) != 1 or readme.count(END) != 1 or readme.index(BEGIN) > readme.index(END):
        raise UserError(f"{README}: expected one '{BEGIN}' line before one '{END}' line")
    head, rest = readme.split(BEGIN)
    return head + results_block(res) + rest.split(END, 1)[1]


@click.command(cls=GuardedCommand)
@click.option("--check", is_flag=True, help="Only compare: exit 1 when the README's block is not the rendered one.")
def main(check: bool) -> None:
    """Render README.md's results block from pipelines/results/results.json."""
    readme = README.read_text(encoding="utf-8")
    new = rendered_readme(readme, json.loads(RESULTS.read_text()))
    if check:
        if new != readme:
            raise UserError(
                f"{README}: its results block is not the one {RESULTS} renders; run python -m pipelines.readme"
            )
        click.echo("README.md: its results block is the rendered one")
        return
    atomic_write(README, new)
    click.echo(f"README.md: results block rendered from {RESULTS}")


if __name__ == "__main__":
    main()
