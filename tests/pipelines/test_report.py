"""The committed reports are rendered from their committed results files alone: the
renderer (``python -m pipelines.report``) rebuilds each one byte for byte."""

import shutil
from pathlib import Path

import pytest

from tests.conftest import assert_rerenders

RESULTS = Path(__file__).resolve().parents[2] / "pipelines" / "results"
#: results file -> the report it renders, both committed
COMMITTED = {
    "results.json": "report.md",
    "archive/temporal/study_cpu-t-centred.json": "archive/temporal/study_cpu-t-centred.md",
    "archive/temporal_study/study_cpu-t-centred.json": "archive/temporal_study/study_cpu-t-centred.md",
    "archive/temporal_study_wide_head/study_cpu-t-centred.json": (
        "archive/temporal_study_wide_head/study_cpu-t-centred.md"
    ),
    "archive/temporal_study_start/study_cpu-t-centred.json": "archive/temporal_study_start/study_cpu-t-centred.md",
    "study.json": "study.md",
    "fidelity/results.json": "fidelity/report.md",
    "fidelity/trained/results.json": "fidelity/trained/report.md",
    "fidelity/trained/surface/results.json": "fidelity/trained/surface/report.md",
    "fidelity/trained/paper/results.json": "fidelity/trained/paper/report.md",
    "tracks/results.json": "tracks/report.md",
    "correction/results.json": "correction/report.md",
    "temporal_study_track/study_cpu-t-centred-16.json": "temporal_study_track/study_cpu-t-centred-16.md",
}


# slow: each renders a whole committed report and its plots (3-6 s)
@pytest.mark.slow
@pytest.mark.parametrize("results, report", COMMITTED.items(), ids=list(COMMITTED))
def test_committed_report_rebuilds_byte_for_byte(tmp_path, results, report):
    source = RESULTS / results
    copy = tmp_path / source.name
    shutil.copy(source, copy)
    assert_rerenders(copy, tmp_path / Path(report).name, (RESULTS / report).read_text())
