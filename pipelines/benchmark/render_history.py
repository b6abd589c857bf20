"""The benchmark's error-against-history section: each temporal DiFF's EPE3D by the number
of past frames its window held, beside the measured Doppler prior and the two-frame DiFF
on the same pairs, and at no history its ratio to the two-frame DiFF with the paired
interval over test subjects.

Rendered from the ``per_pair`` entry of results.json alone. The benchmark's synthetic
test recordings start at frame 0 and have no gaps, so pair K's window held min(K, P) of
its P past frames; P is read off the row's protocol words (``temporal_name``: 'causal N
frames' holds N - 2 past frames, 'centred N frames (uses F future frames' N - 2 - F)."""

from __future__ import annotations

import re

import numpy as np

from diff_model.evaluation.intervals import paired_ratio_interval
from mmflow_data.markdown import table

#: The baselines every history table compares against, on the same pairs.
HISTORY_BASELINES = (("doppler", "Doppler prior"), ("DiFF", "DiFF (two frames)"))
_CAUSAL = re.compile(r"causal (\d+) frames")
_CENTRED = re.compile(r"centred (\d+) frames \(uses (\d+) future frames")


#: The baselines every history table compares against, on the same pairs.
HISTORY_BASELINES = (("doppler", "Doppler prior"), ("DiFF", "DiFF (two frames)"))


_CAUSAL = re.compile(r"causal (\d+) frames")


def past_frames_of(label: str) -> int | None:
    """The past frames of a DiFF-T row's window, from its protocol words; None for
    another row."""
    if (m := _CAUSAL.search(label)) is not None:
        return int(m.group(1)) - 2
    if (m := _CENTRED.search(label)) is not None:
        return int(m.group(1)) - 2 - int(m.group(2))
    return None


def temporal_rows_by_window(methods: dict) -> dict[int, list[str]]:
    """The DiFF-T model rows (no track or oracle rows) grouped by their past frames."""
    out: dict[int, list[str]] = {}
    for name in methods:
        past = past_frames_of(name) if name.startswith("DiFF-T") and "oracle" not in name else None
        if past:
            out.setdefault(past, []).append(name)
    return out


def history_rows(per_pair: dict | None) -> list[str]:
    """The section's lines: one table per window length, a row per number of past frames
    held, and the no-history ratio of each model to the two-frame DiFF."""
    if not per_pair or "DiFF" not in per_pair["methods"]:
        return []
    pairs, methods = per_pair["pairs"], per_pair["methods"]
    ks, subjects = np.array([k for _, k in pairs]), [s for s, _ in pairs]
    md = ["### Error against history", ""]
    md.append(
        "EPE3D (mm) by the past frames each temporal model's window held: a recording's first pairs have few or "
        "none. Every column is scored on the same pairs of the row."
    )
    md.append("")
    notes = []
    for past, names in sorted(temporal_rows_by_window(methods).items()):
        held = np.minimum(ks, past)
        cols = [(key, words) for key, words in HISTORY_BASELINES if key in methods] + [(n, n) for n in names]
        body = []
        for h in range(past + 1):
            sel = held == h
            cells = [
                f"{np.mean(np.asarray(methods[key]['epe3d_mm'])[sel]):.2f}" if sel.any() else "–" for key, _ in cols
            ]
            body.append([f"{h}" + (" (full)" if h == past else ""), int(sel.sum()), *cells])
        md += table(["past frames held", "pairs", *(w for _, w in cols)], body) + [""]
        first = held == 0
        for name in names if first.any() else ():  # no ratio where no scored pair lacks a past
            a, b = np.asarray(methods[name]["epe3d_mm"])[first], np.asarray(methods["DiFF"]["epe3d_mm"])[first]
            lo, hi = paired_ratio_interval(a, b, [s for s, f in zip(subjects, first) if f])
            verdict = (
                "better than the two-frame DiFF"
                if hi < 1.0
                else "**worse than the two-frame DiFF**"
                if lo > 1.0
                else "no measurable difference (1 lies within the interval)"
            )
            notes.append(
                f"- {name}, no past frame ({int(first.sum())} pairs): {a.mean() / b.mean():.2f}× the two-frame "
                f"DiFF [{lo:.2f}, {hi:.2f}]: {verdict}."
            )
    return md + notes + [""]
