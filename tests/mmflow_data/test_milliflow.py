import json

import numpy as np
import pytest
from click.testing import CliRunner

from diff_model.cli import main as dm
from mmflow_data.cli import main as mm
from mmflow_data.files import OutputError, OutputFolder
from mmflow_data.milliflow import MilliFlowError, import_milliflow, read_sample, sample_index
from mmflow_data.shards import ShardDataset
from mmflow_data.synth.milliflow_fixture import write_fixture


@pytest.fixture(scope="module")
def release(shard_dir, tmp_path_factory):
    """A milliFlow-format folder written by the test from the synthetic shards."""
    return write_fixture(shard_dir, tmp_path_factory.mktemp("mf") / "milliflow", max_points=60)


def _write(path, obj):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return path


def test_sample_order_and_fields(tmp_path):
    assert sample_index(tmp_path / "a_b_12.json") == 12 and sample_index(tmp_path / "frame-7.json") == 7
    p = _write(
        tmp_path / "s_0.json",
        {
            "pc1": [[0, 3, 0, 0.5, 2, 0], [0.1, 3, 0, 0.4, 1, 1]],
            "pc2": [[0, 3.01, 0, 0.5]],
            "gt": [[0.01, 3, 0], [0.1, 3.02, 0]],
        },
    )
    s = read_sample(p)
    assert np.allclose(s["flow"], [[0.01, 0, 0], [0, 0.02, 0]])  # gt holds positions, not flow
    assert s["valid"].tolist() == [True, False] and s["label"].tolist() == [2, 1]


@pytest.mark.parametrize(
    "content,needle",
    [
        ("{not json", "not valid JSON"),
        ({"pc2": [[0, 0, 0, 0]], "gt": [[0, 0, 0]]}, "field 'pc1' is missing"),
        ({"pc1": [[0, 0, 0, 0]], "pc2": [[0, 0, 0, 0]], "gt": [[0, 0, 0]]}, "field 'pc1' has shape"),
        ({"pc1": [[0, 0, 0, 0, 1]], "pc2": [[0, 0, 0, 0]], "gt": [[0, 0, 0], [1, 1, 1]]}, "field 'gt' has 2 rows"),
        ({"pc1": [[0, 0, 0, 0, 9]], "pc2": [[0, 0, 0, 0]], "gt": [[0, 0, 0]]}, "column 4"),
        ({"pc1": [["a", 0, 0, 0, 1]], "pc2": [[0, 0, 0, 0]], "gt": [[0, 0, 0]]}, "not a numeric table"),
    ],
)
def test_malformed_files_name_file_and_field(tmp_path, content, needle):
    p = _write(tmp_path / "clip" / "x_3.json", content)
    with pytest.raises(MilliFlowError) as e:
        read_sample(p)
    assert str(p) in str(e.value) and needle in str(e.value)


def test_import_is_resumable_and_skips_bad_files(release, tmp_path):
    bad = release / "train" / "extra" / "clip_0"
    _write(bad / "sample_0.json", "{broken")
    _write(
        bad / "sample_1.json",
        {"pc1": [[0, 3, 0, 0.5, 1, 0]] * 3, "pc2": [[0, 3, 0, 0.5]] * 2, "gt": [[0, 3.01, 0]] * 3},
    )
    out = tmp_path / "shards"
    s = import_milliflow(release, out, progress=False)
    extra = next(c for c in s["clips"] if c["sequence"] == "extra/clip_0")
    assert extra["samples"] == 1 and "not valid JSON" in next(iter(extra["skipped"].values()))
    ds = ShardDataset(out)
    assert not ds.has_doppler and {x["split"] for x in ds.samples} == {"train", "test"}
    sample = ds[0]
    assert "prior_doppler" not in sample and np.all(sample["feat1"][:, 0] == 0)
    assert ds.attrs(0).prior_radial_source.startswith("ground-truth")
    again = import_milliflow(release, out, progress=False)
    assert not again["clips"] and len(again["resumed"]) == len(s["clips"])
    r = CliRunner().invoke(mm, ["import-milliflow", str(release), str(out)])
    assert r.exit_code == 0 and "kept" in r.output


@pytest.mark.slow
def test_train_and_evaluate_on_milliflow(release, tmp_path):
    out = tmp_path / "shards"
    import_milliflow(release, out, progress=False)
    cfg = tmp_path / "mf.json"
    cfg.write_text(
        json.dumps(
            {
                "name": "milliflow",
                "epochs": 1,
                "batch_size": 4,
                "model": {"width": 16, "cost_width": 32, "blocks": 1, "heads": 2, "rational_groups": 4, "time_dim": 16},
            }
        )
    )
    r = CliRunner().invoke(dm, ["train", "--shards", str(out), "--config", str(cfg), "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    ck = str(tmp_path / "run" / "checkpoint.pt")
    r = CliRunner().invoke(dm, ["eval", "--shards", str(out), "--ckpt", ck, "--prior", "radial_gt", "--steps", "2"])
    assert r.exit_code == 0, r.output
    assert "oracle radial prior" in r.output and "left out" in r.output  # no Doppler baseline here
    r = CliRunner().invoke(
        dm, ["eval", "--shards", str(out), "--ckpt", ck, "--prior", "gaussian", "--steps", "2", "--baselines", "zero"]
    )
    assert r.exit_code == 0 and "oracle" not in r.output
    r = CliRunner().invoke(dm, ["eval", "--shards", str(out), "--ckpt", ck, "--prior", "doppler"])
    assert r.exit_code != 0 and "no Doppler measurement" in r.output


def test_milliflow_names_are_contained(tmp_path):

    with OutputFolder(tmp_path / "o") as out:
        with pytest.raises(OutputError, match="plain relative name"):
            out.path("train", "../../x.h5")
        assert out.path("train", "person/clip.h5") == (tmp_path / "o" / "train" / "person" / "clip.h5").resolve()


def test_deep_and_non_utf8_milliflow_files_are_skipped_by_name(shard_dir, tmp_path):

    root = write_fixture(shard_dir, tmp_path / "mf", max_points=20)
    clip = next(p for p in (root / "train").glob("*/*") if p.is_dir())
    (clip / "sample_900.json").write_text("[" * 100000 + "]" * 100000)
    (clip / "sample_901.json").write_bytes(b'{"pc1": "\xff\xfe"}')
    s = import_milliflow(root, tmp_path / "out", progress=False)
    skipped = {k: v for c in s["clips"] for k, v in c["skipped"].items()}
    assert "nested too deeply" in skipped["sample_900.json"] and "not UTF-8" in skipped["sample_901.json"]
    assert sum(s["splits"].values()) > 0


def test_milliflow_values_beyond_float32_and_clips_of_unnumbered_files(tmp_path):
    clip = tmp_path / "mf" / "train" / "p1" / "walk"
    clip.mkdir(parents=True)
    pc1 = [[0.0, 2.0, 0.0, 1.0, 0.0], [1e39, 2.0, 0.0, 1.0, 1.0]]
    (clip / "0.json").write_text(json.dumps({"pc1": pc1, "pc2": [[0, 2, 0, 1]], "gt": [r[:3] for r in pc1]}))
    (clip / "1.json").write_text(json.dumps({"pc1": pc1[:1], "pc2": [[0, 2, 0, 1]], "gt": [pc1[0][:3]]}))
    only = tmp_path / "mf" / "train" / "p2" / "arm"
    only.mkdir(parents=True)
    (only / "notes.json").write_text("{}")
    r = CliRunner().invoke(mm, ["import-milliflow", str(tmp_path / "mf"), str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    assert "beyond float32" in r.output and "p2/arm" in r.output and "0 samples" in r.output
    ds = ShardDataset(tmp_path / "out")
    assert len(ds) == 1 and np.isfinite(ds[0]["pc1"]).all()


def test_an_error_line_starts_its_own_line_behind_a_progress_bar(release, tmp_path):
    """The bar open when the error is raised is cleared first, and never drawn after it."""
    import subprocess
    import sys

    out = tmp_path / "out"
    blocked = next(p for p in (release / "train").iterdir() if p.is_dir())
    (out / "train").mkdir(parents=True)
    (out / "train" / blocked.name).write_text("")  # a file where a clip's folder goes
    r = subprocess.run(
        [sys.executable, "-m", "mmflow_data.cli", "import-milliflow", str(release), str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2, r.stderr
    lines = r.stderr.split("\n")  # as a terminal shows them: each line's text after its last carriage return
    shown = [line.rsplit("\r", 1)[-1].strip() for line in lines]
    error = f"error: {out / 'train' / blocked.name}: a file is in the way where a folder is needed"
    assert [s for s in shown if s][-1] == error and sum(error in line for line in lines) == 1, repr(r.stderr)
