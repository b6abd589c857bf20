"""Error against history: eval's and the benchmark report's tables of EPE3D by the past
frames a temporal model's window held."""

import numpy as np
import pytest

from diff_model.data.clouds import past_frames_held
from diff_model.evaluation.history import history_table
from pipelines.benchmark.render_history import history_rows, past_frames_of


def test_past_frames_held_counts_the_windows_past_frames_present():
    sample = {"window": {-3: {"points": 1}, -2: None, -1: {"points": 1}, 1: {"points": 1}}}
    assert past_frames_held(sample, (-3, -2, -1, 1)) == 2
    assert past_frames_held({}, (-3, -2, -1, 1)) == 0


def test_the_history_table_averages_every_method_on_the_same_pairs():
    per = {
        "model": [{"sequence": "s", "k": k, "epe3d_mm": float(k)} for k in range(4)],
        "prior": [{"sequence": "s", "k": k, "epe3d_mm": 10.0 + k} for k in range(4)],
    }
    rows = history_table(per, {("s", 0): 0, ("s", 1): 1, ("s", 2): 2, ("s", 3): 2})
    assert [(r["past_frames"], r["pairs"]) for r in rows] == [(0, 1), (1, 1), (2, 2)]
    assert rows[2]["epe3d_mm"] == {"model": 2.5, "prior": 12.5}


@pytest.mark.parametrize(
    "label, past",
    [
        ("DiFF-T, causal 8 frames, 24 epochs", 6),
        ("DiFF-T, centred 16 frames (uses 7 future frames, 233 ms), ODE to t = 0.25", 7),
        ("DiFF-T, centred 10 frames (uses 4 future frames, 133 ms)", 4),
        ("DiFF", None),
    ],
)
def test_a_rows_past_frames_come_from_its_protocol_words(label, past):
    assert past_frames_of(label) == past


def test_the_report_section_tables_each_causal_row_by_history_with_its_first_pairs_ratio():
    """Two subjects of 8 pairs; the causal model is 3 mm off at K = 0 and 1 mm after, the
    two-frame DiFF 2 mm everywhere: 1.5x at no history, and the table's rows by K."""
    pairs = [[f"s{s}", k] for s in range(2) for k in range(8)]
    causal = [3.0 + 0.1 * s if k == 0 else 1.0 for s in range(2) for k in range(8)]
    methods = {
        "doppler": {"epe3d_mm": [4.0] * 16},
        "DiFF": {"epe3d_mm": [2.0] * 16},
        "DiFF-T, causal 8 frames": {"epe3d_mm": causal},
        "part track with predicted labels (no flow network), causal 8 frames": {"epe3d_mm": [9.0] * 16},
    }
    md = history_rows({"pairs": pairs, "methods": methods})
    head = "| past frames held | pairs | Doppler prior | DiFF (two frames) | DiFF-T, causal 8 frames |"
    assert head in md
    assert "| 0 | 2 | 4.00 | 2.00 | 3.05 |" in md and "| 6 (full) | 4 | 4.00 | 2.00 | 1.00 |" in md
    (note,) = [line for line in md if line.startswith("- DiFF-T, causal 8 frames, no past frame")]
    assert "**worse than the two-frame DiFF**" in note
    assert np.isclose(float(note.split("(2 pairs): ")[1].split("×")[0]), 3.05 / 2.0, atol=0.005)


def test_the_section_holds_without_pairs_of_no_history():
    """Pairs left out of every row (changed points) can take all of a history's pairs:
    the row says '–' and no ratio is quoted for it."""
    pairs = [[f"s{s}", k] for s in range(2) for k in range(3, 8)]
    methods = {"DiFF": {"epe3d_mm": [2.0] * 10}, "DiFF-T, causal 8 frames": {"epe3d_mm": [1.0] * 10}}
    md = history_rows({"pairs": pairs, "methods": methods})
    assert "| 0 | 0 | – | – |" in md and "| 3 | 2 | 2.00 | 1.00 |" in md
    assert not [line for line in md if "no past frame" in line]
