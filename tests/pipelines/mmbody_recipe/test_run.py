"""The mmBody recipe on a synthetic root: it resumes, and its report re-renders."""

import pytest

from pipelines.mmbody_recipe.plan import MmBodyPlan
from pipelines.mmbody_recipe.run import run_mmbody
from tests.conftest import assert_rerenders


@pytest.mark.slow
def test_mmbody_recipe_resumes(synth_root, tmp_path):
    out = tmp_path / "mm"
    plan = MmBodyPlan(config="tiny", split="all", epochs=1, steps=2)
    run_mmbody(synth_root, out, plan, progress=False)
    ck = out / "run" / "checkpoint.pt"
    mtime = ck.stat().st_mtime_ns
    report = run_mmbody(synth_root, out, plan, progress=False)
    assert ck.stat().st_mtime_ns == mtime  # finished training is not redone
    text = report.read_text()
    assert "| DiFF |" in text
    assert_rerenders(out / "results.json", report, text)
