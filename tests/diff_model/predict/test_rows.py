"""Rows' stable ids: rendered from their fields, unique per label, found by id."""

import pytest

from diff_model.config import CONFIGS
from diff_model.model.temporal import TemporalDiFF
from diff_model.predict.baselines import ORACLE_BASELINES, UNTRAINED, PartTrack
from diff_model.predict.predictors import TemporalPredictor
from diff_model.predict.rows import Row, row_label, rows_table, slug


def test_ids_spell_the_fields_that_set_a_row_apart():
    assert Row("diff", variant="DiFF w/o Doppler prior").id == "diff-w-o-doppler-prior"
    assert Row("diff", variant="DiFF", oracle="radial_gt").id == "diff/oracle=radial_gt"
    long = Row("diff-t", variant="DiFF-T centred 16 frames", protocol="centred", window_frames=16, end_time=0.25)
    assert long.id == "diff-t-centred-16-frames/t_end=0.25"
    start = Row("diff-t", variant="DiFF-T causal", protocol="causal", window_frames=8, start_only=True)
    assert start.id == "diff-t-causal/start"
    track = Row("part-track", protocol="causal", window_frames=8, oracle="labels")
    assert track.id == "part-track/causal-8/oracle=labels"
    assert Row("diff", samples=16).id == "diff/samples=16" and slug(" A, b/c ") == "a-b-c"


def test_the_predictors_rows_are_named_apart():
    cfg = CONFIGS["tiny-t-causal"]
    model = TemporalDiFF(cfg.model)
    preds = [
        TemporalPredictor(model, cfg),
        TemporalPredictor(model, cfg, steps=0),
        TemporalPredictor(model, cfg, oracle_labels=True),
        TemporalPredictor(model, cfg, prior="radial_gt", oracle_labels=True),
        PartTrack(cfg.model.window_offsets, cfg.model.parts),
        *(c() for c in UNTRAINED.values()),
        *(c() for c in ORACLE_BASELINES.values()),
    ]
    table = rows_table({p.name: p.row for p in preds})
    assert len(table) == len(preds) and {r["label"] for r in table.values()} == {p.name for p in preds}
    frames = len(cfg.model.window_offsets) + 1
    assert table[f"diff-t/causal-{frames}/start"]["start_only"]
    assert f"diff-t/causal-{frames}/oracle=radial_gt+labels" in table
    assert row_label({"rows": table}, "doppler") == "doppler"


def test_two_labels_with_one_id_are_refused_and_a_missing_id_is_named():
    with pytest.raises(ValueError, match="share the id 'zero'"):
        rows_table({"zero flow": Row("zero"), "zero": Row("zero")})
    with pytest.raises(KeyError, match="no row 'diff'.*rows: zero"):
        row_label({"rows": rows_table({"zero": Row("zero")})}, "diff")
