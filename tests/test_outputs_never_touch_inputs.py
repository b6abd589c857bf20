"""The output-path rule: no output is, holds or lies inside one of the command's inputs,
whatever the flags; each refusal is one line naming both paths, and the input's bytes are
unchanged afterwards."""

import shutil
import zlib
from dataclasses import replace
from pathlib import Path

import pytest
from click.testing import CliRunner

from diff_model.cli import main as dm
from diff_model.config import CONFIGS, RunOptions
from diff_model.training.loop import train
from mmflow_data.cli import main as mm
from tests.conftest import copy_raw_root, predict_args
from tests.test_faults import one_line_error

TINY = replace(CONFIGS["tiny"], epochs=1, max_train_samples=4)


def digest(path: Path) -> list[tuple[str, int, int]]:
    """Each file under a folder (or the file itself): its name, size and CRC-32 of its
    bytes. It catches any change a command could make by mistake; CRC-32 rather than a
    cryptographic hash, since a raw root holds the 227 MB body model and sha256 read it
    3.5x slower."""
    files = sorted([path] if path.is_file() else (p for p in path.rglob("*") if p.is_file()))
    return [(str(f.relative_to(path.parent)), f.stat().st_size, zlib.crc32(f.read_bytes())) for f in files]


@pytest.fixture
def copied(shard_dir, synth_root, tmp_path):
    """A raw root and its shards side by side in a folder P of this test's own."""
    copy_raw_root(synth_root, tmp_path / "P" / "raw")
    mm_run = CliRunner().invoke(mm, ["prepare", str(tmp_path / "P" / "raw"), str(tmp_path / "P" / "shards")])
    assert mm_run.exit_code == 0, mm_run.output
    return tmp_path / "P"


def test_export_never_deletes_the_shards_or_the_raw_data(copied):
    before = digest(copied)
    for dest in (copied, copied / "shards", copied / "shards" / "x", copied / "raw" / "train"):
        r = CliRunner().invoke(mm, ["export", str(copied / "shards"), str(dest), "--overwrite"])
        one_line_error(r, "refusing to", str(dest.resolve()))
    assert digest(copied) == before


def test_prepare_never_writes_into_a_raw_root_named_like_a_split(synth_root, tmp_path):
    nest = tmp_path / "nest"
    shutil.copytree(synth_root / "train", nest / "train" / "train")  # a raw root called 'train'
    before = digest(nest)
    one_line_error(
        CliRunner().invoke(mm, ["prepare", str(nest / "train"), str(nest)]),
        "holds the input",
        str((nest / "train").resolve()),
    )
    split = tmp_path / "split.json"
    split.write_text('{"train/sequence_0": "raw", "train/sequence_1": "raw"}')
    copy_raw_root(synth_root, tmp_path / "Q" / "raw")
    one_line_error(
        CliRunner().invoke(mm, ["prepare", str(tmp_path / "Q" / "raw"), str(tmp_path / "Q"), "--split", str(split)]),
        "holds the input",
    )
    assert digest(nest) == before and sorted(p.name for p in (tmp_path / "Q").iterdir()) == ["raw"]


@pytest.mark.slow
def test_synth_never_deletes_the_body_model_it_was_given(synth_root, tmp_path):
    root = tmp_path / "R"
    shutil.copytree(synth_root, root)
    model = next((root / "body_model").glob("*.npz"))
    before = digest(model)
    r = CliRunner().invoke(
        mm, ["synth", str(root), "--overwrite", "--body-model", str(model), "--sequences", "1", "--frames", "2"]
    )
    one_line_error(r, "refusing to write", str(model.resolve()))
    assert digest(model) == before


def test_inspect_never_replaces_the_shard_or_its_index(copied):
    shard = copied / "shards" / "train" / "train" / "sequence_0.h5"
    before = digest(copied / "shards")
    one_line_error(
        CliRunner().invoke(mm, ["inspect", str(shard), "--animate", str(shard)]), "refusing to replace", str(shard)
    )
    one_line_error(
        CliRunner().invoke(
            mm, ["inspect", str(shard), "--frame", "1", "--plot", str(copied / "shards" / "index.json")]
        ),
        "refusing to write inside",
    )
    one_line_error(
        CliRunner().invoke(mm, ["inspect", str(shard), "--frame", "1", "--plot", str(copied / "shards" / "view.png")]),
        "refusing to write inside",
        str((copied / "shards").resolve()),
    )
    assert digest(copied / "shards") == before


def test_an_output_format_must_be_one_its_writer_makes(shard_dir, tmp_path):
    shard = shard_dir / "train" / "train" / "sequence_0.h5"
    one_line_error(
        CliRunner().invoke(mm, ["inspect", str(shard), "--animate", str(tmp_path / "a.avi")]), "a.avi", "GIF or MP4"
    )
    one_line_error(
        CliRunner().invoke(mm, ["inspect", str(shard), "--frame", "1", "--plot", str(tmp_path / "p.jpg")]),
        "p.jpg",
        ".png",
    )
    (tmp_path / "dir.png").mkdir()
    one_line_error(
        CliRunner().invoke(mm, ["inspect", str(shard), "--frame", "1", "--plot", str(tmp_path / "dir.png")]),
        "names a folder",
    )
    assert not (tmp_path / "a.avi").exists() and not (tmp_path / "p.jpg").exists()


@pytest.mark.slow
def test_predict_and_eval_never_replace_the_checkpoint_or_the_shards(shard_dir, tmp_path):
    run = tmp_path / "run"
    train(shard_dir, TINY, run, RunOptions(progress=False))
    ckpt = run / "checkpoint.pt"
    shard = shard_dir / "test" / "test" / "lab1" / "sequence_0.h5"
    if not shard.exists():
        shard = next((shard_dir / "test").rglob("*.h5"))
    before = digest(ckpt), digest(shard_dir)
    one_line_error(
        CliRunner().invoke(dm, predict_args(ckpt, shard, 0, ckpt)), "refusing to replace", str(ckpt.resolve())
    )
    one_line_error(
        CliRunner().invoke(dm, predict_args(ckpt, shard, 0, shard_dir / "p.npy")), "refusing to write inside"
    )
    one_line_error(
        CliRunner().invoke(
            dm, ["eval", "--shards", str(shard_dir), "--ckpt", str(ckpt), "--out", str(shard_dir / "eval")]
        ),
        "refusing to write inside",
    )
    one_line_error(
        CliRunner().invoke(dm, ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(shard_dir)]),
        "refusing to replace",
    )
    assert (digest(ckpt), digest(shard_dir)) == before


@pytest.mark.slow
def test_a_destination_that_is_a_folder_is_named_as_itself(shard_dir, tmp_path):
    run = tmp_path / "run"
    train(shard_dir, TINY, run, RunOptions(progress=False))
    shard = next((shard_dir / "test").rglob("*.h5"))
    (tmp_path / "p.npy").mkdir()
    err = one_line_error(
        CliRunner().invoke(dm, predict_args(run / "checkpoint.pt", shard, 0, tmp_path / "p.npy")), "p.npy", "folder"
    )
    assert ".tmp" not in err
