"""Command-line options that click checks: ranges and finite numbers are refused in one line,
before any work, by the option's own name."""

import pytest
from click.testing import CliRunner

from diff_model.cli import main as dm
from mmflow_data.cli import main as mm


def test_negative_frames_are_refused_by_the_option():
    for runner, args in (
        (mm, ["inspect", ".", "--frame", "-1"]),
        (dm, ["predict", "--ckpt", "c", ".", "--frame", "-1"]),
    ):
        r = CliRunner().invoke(runner, args)
        assert r.exit_code == 2 and "Invalid value for '--frame': -1 is not in the range x>=0" in r.output, r.output


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_float_options_refuse_values_that_are_not_finite(own_shards, tmp_path, value):
    r = CliRunner().invoke(mm, ["synth", str(tmp_path / "s"), "--dropout", value])
    assert r.exit_code == 2 and "Invalid value for '--dropout'" in r.output, r.output  # NaN passed click's range
    args = ["eval", "--shards", str(own_shards), "--ckpt", str(tmp_path / "c.pt"), "--spread-scale", value]
    r = CliRunner().invoke(dm, args)
    assert r.exit_code == 2 and "is not a finite number" in r.output, r.output
    assert not (tmp_path / "s").exists()
