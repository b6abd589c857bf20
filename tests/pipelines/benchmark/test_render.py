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


def test_the_translation_bound_sits_beside_each_track_on_annotation_labels():
    from diff_model.config import ORACLE_LABELS, PART_MEAN_FLOW, PART_MEAN_TRACK
    from pipelines.benchmark.render_temporal import translation_bound_rows

    aggregates = {
        "doppler": {"epe3d_mm": 8.0},
        PART_MEAN_FLOW: {"epe3d_mm": 2.0},
        PART_MEAN_TRACK: {"epe3d_mm": 3.0},
        f"part track, causal 8 frames {ORACLE_LABELS}": {"epe3d_mm": 4.0},
        "part track, causal 8 frames": {"epe3d_mm": 5.0},  # predicted labels: not beside the bound
    }
    text = "\n".join(translation_bound_rows(aggregates))
    assert "| per-part mean annotated flow (the bound) | 2.00 | 0.25 |" in text
    assert "| measured prior + the tangential share of that flow (a perfect track) | 3.00 | 0.38 |" in text
    assert "| part track, causal 8 frames | 4.00 | 0.50 |" in text and "5.00" not in text
    assert translation_bound_rows({"doppler": {"epe3d_mm": 8.0}}) == []  # a run without the oracle row


def _pairs(subjects_errors: dict[str, list[float]]) -> list[dict]:
    """Per-pair rows of one method: subject -> its pairs' EPE3D (mm)."""
    return [
        {"sequence": s, "k": k, "epe3d_mm": e} for s, errors in subjects_errors.items() for k, e in enumerate(errors)
    ]


def test_each_temporal_model_over_its_start_per_subject_counts_the_subjects_it_helps():
    from pipelines.benchmark.render_temporal import start_subject_rows

    model, track = "DiFF-T, causal 8 frames", "part track with predicted labels (no flow network), causal 8 frames"
    results = {
        model: {"per_sample": _pairs({"a": [1.0, 3.0], "b": [6.0, 6.0]})},
        track: {"per_sample": _pairs({"a": [4.0, 4.0], "b": [4.0, 4.0]})},
        "DiFF": {"per_sample": _pairs({"a": [9.0, 9.0], "b": [9.0, 9.0]})},  # no track: no column
    }
    text = "\n".join(start_subject_rows(results, {model: "diff-t-causal"}))
    assert "| subject | diff-t-causal |" in text
    assert "| a | 0.50 |" in text and "| b | 1.50 |" in text  # a: mean 2 over 4; b: 6 over 4
    assert "| below its start on | 1 of 2 |" in text
    assert start_subject_rows({"DiFF": results["DiFF"]}) == []


def test_the_start_target_needs_the_ratio_and_its_interval_below_one():
    from pipelines.benchmark.render_temporal import START_RATIO_TARGET, start_target_words

    assert start_target_words({"value": START_RATIO_TARGET - 0.1, "ci95": [0.7, 0.95]}).endswith(": met")
    assert "not met" in start_target_words({"value": START_RATIO_TARGET - 0.1, "ci95": [0.6, 1.02]})
    assert "not met" in start_target_words({"value": START_RATIO_TARGET + 0.01, "ci95": [0.8, 0.99]})


def test_a_ratio_that_rounds_onto_its_target_is_not_met():
    from pipelines.benchmark.render_temporal import target_words

    assert target_words(0.2819, 0.28) == "0.282 > 0.28: **not met**"
    assert target_words(0.28, 0.28) == "0.280 ≤ 0.28: met"
