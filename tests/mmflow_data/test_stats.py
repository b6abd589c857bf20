"""`mmflow stats` and `mmflow doppler-check` (``mmflow_data.stats``): what they report, and the
shards they refuse in one line."""

import h5py
from click.testing import CliRunner

from mmflow_data.cli import main as mm
from mmflow_data.milliflow import import_milliflow
from mmflow_data.synth.milliflow_fixture import write_fixture
from tests.conftest import one_line_error


def test_doppler_check_without_doppler(shard_dir, tmp_path):

    mf = tmp_path / "mf"
    import_milliflow(write_fixture(shard_dir, tmp_path / "mfraw", max_points=30), mf, progress=False)
    one_line_error(CliRunner().invoke(mm, ["doppler-check", str(mf)]), "no Doppler")


def test_stats_names_a_shard_whose_raw_source_is_not_its_sequence(own_shards):
    shard = next(own_shards.rglob("sequence_0.h5"))
    for source in ("/", "relative/train/sequence_0", "/elsewhere/sequence_9"):
        with h5py.File(shard, "r+") as f:
            f.attrs["source_path"] = source
        r = CliRunner().invoke(mm, ["stats", str(own_shards), "--fidelity-pairs", "2"])
        one_line_error(r, f"{shard}: its raw source '{source}' does not end in its sequence")


def test_stats_fidelity_pairs_below_zero(shard_dir):
    r = CliRunner().invoke(mm, ["stats", str(shard_dir), "--fidelity-pairs", "-1"])
    assert r.exit_code == 2 and "--fidelity-pairs" in r.output and "Traceback" not in r.output


def test_stats_names_a_shard_of_another_schema_version(own_shards):
    """A schema 3 shard among schema 4 ones lacks the error bound the others hold."""
    shard = next(own_shards.rglob("sequence_0.h5"))
    with h5py.File(shard, "r+") as f:
        f.attrs["schema_version"] = 3
        del f["gt_error_bound_m"], f["label_margin_m"]
    one_line_error(
        CliRunner().invoke(mm, ["stats", str(own_shards), "--fidelity-pairs", "0"]),
        f"{shard}: shard schema version 3 among shards of version 4",
    )
