"""Error against history: each method's error by how many of a temporal model's past
frames a pair's window held (``data.clouds.past_frames_held``).

A causal model's first pairs of a recording have a window with few or no past frames (the
recording starts there); their error says what the model does without history. Pure
functions on samples and per-sample metric rows.
"""

from __future__ import annotations

import numpy as np

from mmflow_data.markdown import table


def history_table(per_sample: dict[str, list[dict]], histories: dict[tuple[str, int], int]) -> list[dict]:
    """One row per number of past frames held (``histories``: (sequence, K) -> frames, for
    one window): its pairs and every method's mean EPE3D (mm) over those same pairs."""
    rows = []
    for held in sorted(set(histories.values())):
        pairs = {p for p, h in histories.items() if h == held}
        row = {"past_frames": held, "pairs": len(pairs), "epe3d_mm": {}}
        for name, per in per_sample.items():
            mine = [m["epe3d_mm"] for m in per if (m["sequence"], int(m["k"])) in pairs]
            if len(mine) == len(pairs):
                row["epe3d_mm"][name] = float(np.mean(mine))
        rows.append(row)
    return rows


def history_markdown(name: str, rows: list[dict]) -> list[str]:
    """The lines of one model's error-against-history table: one row per number of past
    frames held, with every method's EPE3D on those pairs."""
    methods = list(rows[0]["epe3d_mm"]) if rows else []
    body = [
        [r["past_frames"], r["pairs"], *(f"{r['epe3d_mm'][m]:.2f}" if m in r["epe3d_mm"] else "–" for m in methods)]
        for r in rows
    ]
    return [f"**EPE3D (mm) by the past frames {name}'s window held**", ""] + table(
        ["past frames", "pairs", *methods], body
    )
