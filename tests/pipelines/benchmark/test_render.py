"""The benchmark report's sentences, from numbers given here."""


def test_the_report_sentences_say_what_given_numbers_say():
    """The ratio and the FLOT verdict from numbers written here, not recomputed the way
    the renderer computes them (which would pass whatever it does)."""
    from pipelines.benchmark.render import flot_sentence
    from pipelines.report_blocks import against_prior

    aggregates = {
        "DiFF": {"epe3d_mm": 6.0, "acc3d_strict": 90.0},
        "doppler": {"epe3d_mm": 8.0, "acc3d_strict": 95.0},
        "zero": {"epe3d_mm": 10.0},
        "flot": {"epe3d_mm": 12.0},
    }
    assert against_prior(aggregates) == (
        "DiFF / Doppler prior on EPE3D: **0.75** (6.00 against 8.00 mm). DiFF's Acc3D Strict, 90.00 %, is "
        "**below** the prior's (95.00 %)."
    )
    assert "DiFF, **loses to** zero flow (12.00 against 10.00 mm)" in flot_sentence(aggregates, 1.0)[0]
    aggregates["flot"]["epe3d_mm"] = 9.5
    assert "DiFF, beats zero flow (9.50 against 10.00 mm)" in flot_sentence(aggregates, 1.0)[0]
