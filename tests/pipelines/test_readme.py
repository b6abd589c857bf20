"""The README's results block is rendered from the committed results.json alone."""

import json

import pytest

from mmflow_data.errors import UserError
from pipelines.readme import BEGIN, README, RESULTS, rendered_readme


def test_the_committed_readme_block_is_the_rendered_one():
    readme, res = README.read_text(encoding="utf-8"), json.loads(RESULTS.read_text())
    assert rendered_readme(readme, res) == readme


def test_a_number_edited_by_hand_or_a_lost_marker_is_caught():
    readme, res = README.read_text(encoding="utf-8"), json.loads(RESULTS.read_text())
    epe = f"| {res['methods']['DiFF']['epe3d_mm']:.2f} |"
    assert epe in readme
    edited = readme.replace(epe, "| 1.00 |", 1)
    assert rendered_readme(edited, res) == readme != edited
    with pytest.raises(UserError, match="expected one"):
        rendered_readme(readme.replace(BEGIN, ""), res)
    res["methods"].pop("DiFF")
    with pytest.raises(UserError, match="not in the benchmark's results"):
        rendered_readme(readme, res)
