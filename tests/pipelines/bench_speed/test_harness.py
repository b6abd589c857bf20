"""The speed benchmark's timing harness."""

import pytest


def test_a_speed_row_is_the_median_of_its_interleaved_repeats():
    """Times (s) in, the row's fields out: medians in ms, the median of the per-repeat
    ratios (not the ratio of the medians) and their interquartile range."""
    from pipelines.bench_speed.harness import ratio_fields

    row = ratio_fields([1.0, 3.0, 4.0], [1.0, 4.0, 2.0])  # per-repeat ratios 1, 0.75, 2
    assert row["median_ms"] == pytest.approx(3000.0) and row["against_ms"] == pytest.approx(2000.0)
    assert row["ratio"] == pytest.approx(1.0)  # the medians' ratio would be 1.5
    assert row["ratio_spread"] == pytest.approx([0.875, 1.5])
