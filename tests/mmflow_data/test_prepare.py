import json
import re
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from mmflow_data.annotate import joint_part, vertex_parts
from mmflow_data.cli import main
from mmflow_data.files import OutputFolder
from mmflow_data.mmbody import MmBodyRoot, Sequence
from mmflow_data.prepare import (
    PrepareConfig,
    annotate_raw_pair,
    prepare,
    read_skin_weights,
    reference_vertex_parts,
    split_of,
)
from mmflow_data.shards import (
    SCHEMA_VERSION,
    ShardAttrs,
    ShardDataset,
    ShardError,
    ShardFile,
    read_attrs,
    redo_reason,
    shard_samples,
    write_sequence_shard,
)
from mmflow_data.stats import doppler_check
from mmflow_data.synth import RadarConfig, SynthConfig, synthesize
from mmflow_data.synth.write import MODEL_FILE
from tests.conftest import assert_drawn_png, copy_sequence, link_body_model, one_line_error

#: The default (surface) rule's median error against the truth (mm) on 5 pairs of the
#: shared synthetic root (``conftest.SMALL``), as measured: a regression of 1.5x fails (the
#: rigid rule's, 0.605 mm, is one of 7x).
FIDELITY_MEDIAN_MM = 0.0835


@pytest.fixture(scope="module")
def shards(shard_dir, tmp_path_factory):
    """This module's copy of the shared test shards (``conftest.own_shards``, once per module)."""
    out = tmp_path_factory.mktemp("shards") / "out"
    shutil.copytree(shard_dir, out)
    return out


def test_shard_schema_and_reader(shards):
    index = json.loads((shards / "index.json").read_text())
    assert index["schema_version"] == SCHEMA_VERSION and index["splits"] == {"test": 7, "train": 14}
    ds = ShardDataset(shards, "train")
    assert len(ds) == 14
    s = ds[3]
    n = len(s["pc1"])
    assert s["pc1"].dtype == np.float32 and s["flow"].shape == (n, 3) and s["part"].dtype == np.uint8
    assert s["part_transforms"].shape == (20, 4, 4) and s["part_transforms"].dtype == np.float64
    assert s["feat1"].shape == (n, 2) and s["pc2"].shape[1] == 3
    assert "flow_true" in s  # synthetic truth carried along
    with h5py.File(shards / ds.samples[0]["file"]) as f:
        assert f.attrs["solver"] == "kinematic" and f.attrs["radius_m"] == 0.15
        assert f["points"].compression == "gzip" and list(f["frames/k"][()]) == list(range(8))
        assert not f["frames/has_flow"][7] and f["frames/has_flow"][:7].all()  # the last frame has no K+1
        assert f["points"].shape[0] == f["frames/offset"][-1] == f["flow"].shape[0]
        assert f["part_transforms"].shape == (8, 20, 4, 4) and not f["frames/present/flow"][7]
    sf = ShardFile(shards / ds.samples[3]["file"])
    frame = sf.frame(ds.samples[3]["k"])
    assert np.array_equal(frame["points"], s["pc1"]) and np.array_equal(frame["flow"], s["flow"])
    last = sf.frame(7)
    assert "flow" not in last and "part_transforms" not in last and len(last["points"]) == sf.count(7)
    sf.close()


def test_shard_writer_round_trips_ragged_frames(tmp_path):
    """Frames of different sizes, an empty frame, a field only some frames have, names."""
    rng = np.random.default_rng(0)
    frames = {}
    for k, n in ((0, 5), (1, 0), (2, 3), (4, 70)):
        frames[k] = {"points": rng.normal(size=(n, 3)), "power": rng.normal(size=n), "empty": n == 0, "name": f"f{k}"}
        if k in (0, 1):
            frames[k].update(
                flow=rng.normal(size=(n, 3)),
                flow_valid=rng.random(n) > 0.5,
                part_transforms=rng.normal(size=(20, 4, 4)),
            )
    path = tmp_path / "s.h5"
    write_sequence_shard(path, frames, ShardAttrs(split="train", sequence="s"))
    sf = ShardFile(path)
    for k, rec in frames.items():
        got = sf.frame(k)
        assert got["name"] == f"f{k}" and got["empty"] == (k == 1) and got["has_flow"] == ("flow" in rec)
        assert set(got) - {"k", "empty", "has_flow", "name"} == set(rec) - {"empty", "name"}
        for name in set(rec) - {"empty", "name"}:
            assert np.allclose(got[name], rec[name], atol=1e-6) and got[name].shape == np.shape(rec[name])
    assert 3 not in sf and 4 in sf
    sf.close()
    assert [(x["k"], x["points"], x["points_next"]) for x in shard_samples(path, "s.h5")] == [(0, 5, 0), (1, 0, 3)]
    with pytest.raises(ValueError, match="frame 2: 'power' has 2 rows"):
        write_sequence_shard(
            tmp_path / "bad.h5",
            {2: {"points": np.zeros((3, 3)), "power": np.zeros(2)}},
            ShardAttrs(split="train", sequence="s"),
        )
    assert not (tmp_path / "bad.h5").exists()


def test_flow_matches_truth_closely(shards):
    ds = ShardDataset(shards)
    e = np.concatenate([np.linalg.norm(ds[i]["flow"] - ds[i]["flow_true"], axis=1) for i in range(len(ds))])
    assert np.median(e) < 0.005  # the annotation is within a few mm of the true motion


def test_resume_after_half_written_shard(synth_root, tmp_path):
    out = tmp_path / "out"
    prepare(synth_root, out, PrepareConfig(), progress=False)
    victim = out / "train" / "train" / "sequence_1.h5"
    good = out / "train" / "train" / "sequence_0.h5"
    mtime = good.stat().st_mtime_ns
    victim.write_bytes(victim.read_bytes()[:2000])  # as if killed mid-write
    (victim.parent / "sequence_0.h5.tmp").write_bytes(b"junk")
    s = prepare(synth_root, out, PrepareConfig(), progress=False)
    assert [q["sequence"] for q in s["sequences"]] == ["train/sequence_1"]
    assert good.stat().st_mtime_ns == mtime and not (victim.parent / "sequence_0.h5.tmp").exists()
    assert len(ShardDataset(out)) == 21


def test_bad_frames_are_skipped_and_counted(synth_root, tmp_path):
    raw = tmp_path / "raw"
    copy_sequence(synth_root, raw)
    (raw / "train" / "sequence_0" / "radar" / "frame_3.npy").write_bytes(b"broken")
    with np.load(raw / "train" / "sequence_0" / "mesh" / "frame_5.npz") as z:
        d = dict(z)
    d["vertices"][0] = np.nan
    np.savez(raw / "train" / "sequence_0" / "mesh" / "frame_5.npz", **d)
    d["joints"][:] += 100.0  # skeleton far from every return: an empty crop
    np.savez(raw / "train" / "sequence_0" / "mesh" / "frame_6.npz", **{**d, "vertices": np.full((10475, 3), 100.0)})
    s = prepare(raw, tmp_path / "out", PrepareConfig(), progress=False)["sequences"][0]
    assert set(s["skipped"]) == {"3", "5"} and "frame_3.npy" in s["skipped"]["3"] and "NaN" in s["skipped"]["5"]
    assert s["empty"] == 1
    sf = ShardFile(tmp_path / "out" / "train" / "train" / "sequence_0.h5")
    assert sf.frame(6)["empty"] and sf.frame(6)["points"].shape == (0, 3) and 3 not in sf and 5 not in sf
    sf.close()
    assert (synth_root / "train" / "sequence_0" / "radar" / "frame_3.npy").stat().st_size > 100  # raw untouched


def test_broken_truth_sidecar_leaves_the_pair_without_flow_true(synth_root, tmp_path):
    raw = tmp_path / "raw"
    copy_sequence(synth_root, raw)
    (raw / "train" / "sequence_0" / "truth" / "frame_2.npz").write_bytes(b"not a zip")
    prepare(raw, tmp_path / "out", PrepareConfig(), progress=False)
    ds = ShardDataset(tmp_path / "out")
    by_k = {ds.samples[i]["k"]: ds[i] for i in range(len(ds))}
    assert "flow_true" not in by_k[2] and "flow_true" in by_k[1] and "flow" in by_k[2]
    assert "frame_2.npz" in ds.attrs().truth_unreadable["2"]


def test_raw_pair_annotation_equals_the_shard(synth_root, shards):
    """What ``mmflow inspect`` computes in memory is what ``prepare`` wrote."""
    seq = MmBodyRoot(synth_root).sequences[0]
    ds = ShardDataset(shards)
    i = next(i for i, x in enumerate(ds.samples) if x["sequence"] == seq.seq_id and x["k"] == 3)
    s = ds[i]
    rec, _, _, vpart = annotate_raw_pair(seq, 3, PrepareConfig())
    assert np.array_equal(rec["raw_index"], s["raw_index"]) and np.array_equal(rec["part"], s["part"])
    assert np.allclose(rec["flow"], s["flow"], atol=1e-7)
    assert np.allclose(rec["part_transforms"], s["part_transforms"], equal_nan=True)
    assert np.allclose(rec["part_residual_mm"], s["part_residual_mm"], rtol=1e-6, equal_nan=True)
    assert len(vpart) == 10475


def test_vertex_parts_are_fixed_per_sequence(synth_root, tmp_path):
    """Vertices keep one part for the whole sequence: the nearest bone at the first
    finite mesh (a NaN first mesh is passed over)."""
    src = synth_root / "train" / "sequence_0"
    raw = tmp_path / "raw" / "train" / "sequence_0"
    shutil.copytree(src, raw)
    seq = Sequence("train/sequence_0", raw)
    m1 = seq.mesh(1)
    ref = reference_vertex_parts(seq)
    assert np.array_equal(ref, vertex_parts(seq.mesh(0).vertices, seq.mesh(0).joints))
    assert not np.array_equal(ref, vertex_parts(seq.mesh(7).vertices, seq.mesh(7).joints))  # poses move borders
    with np.load(raw / "mesh" / "frame_0.npz") as z:
        d = dict(z)
    d["vertices"][0] = np.nan
    np.savez(raw / "mesh" / "frame_0.npz", **d)
    assert np.array_equal(
        reference_vertex_parts(Sequence("train/sequence_0", raw)), vertex_parts(m1.vertices, m1.joints)
    )


def test_refuses_to_write_inside_or_around_raw(synth_root):
    with pytest.raises(ValueError, match="inside the input"):
        prepare(synth_root, synth_root / "shards", PrepareConfig(), progress=False)
    with pytest.raises(ValueError, match="holds the input"):  # OUT/train would be the raw train folder
        prepare(synth_root, synth_root.parent, PrepareConfig(), progress=False)


def test_paper_split():
    assert split_of("train/sequence_6", "paper") == "test" and split_of("train/sequence_16", "paper") == "train"
    assert split_of("train/sequence_19", "paper") == "test" and split_of("test/lab1/sequence_0", "paper") is None


@pytest.mark.parametrize(
    "version,fault",
    [
        (99, "shard schema version 99 was written by a newer mmflow (this one reads 3, 4); upgrade mmflow"),
        ("4", "damaged file: its schema_version '4' is not a number"),
        (2, "shard schema version 2 is not supported (this one reads 3, 4); re-run 'mmflow prepare'"),
    ],
)
def test_unknown_schema_version(shards, tmp_path, version, fault):
    """An index or a shard of a version this package does not read says what to do:
    upgrade mmflow for a newer one (prepare would write an older), prepare again for an older."""
    bad = tmp_path / "bad"
    shutil.copytree(shards, bad)
    idx = json.loads((bad / "index.json").read_text())
    idx["schema_version"] = version
    (bad / "index.json").write_text(json.dumps(idx))
    with pytest.raises(ShardError, match=re.escape(f"index.json: {fault}")):
        ShardDataset(bad)
    shard = next(bad.rglob("*.h5"))
    with h5py.File(shard, "a") as f:
        f.attrs["schema_version"] = version
    with pytest.raises(ShardError, match=re.escape(f"{shard.name}: {fault}")):
        ShardFile(shard)


@pytest.mark.slow
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_doppler_check_recovers_sign(tmp_path, sign):
    raw = tmp_path / "raw"
    synthesize(
        raw,
        SynthConfig(train_sequences=1, test_scenes=(), frames=6, seed=5, radar=RadarConfig(doppler_sign=sign)),
        progress=False,
    )
    fit = doppler_check(raw, PrepareConfig())
    assert fit.sign == int(sign) and abs(fit.effective_fps - 30.0) < 3.0 and abs(fit.correlation) > 0.8
    assert bool(fit.warnings) == (sign < 0)
    r = CliRunner().invoke(main, ["doppler-check", str(raw), "--doppler-sign", str(int(sign))])
    assert r.exit_code == 0 and f"sign {int(sign):+d}" in r.output and "warning" not in r.output


@pytest.mark.slow
def test_cli_inspect_stats_export(synth_root, shards, tmp_path):
    shard = shards / "train" / "train" / "sequence_0.h5"
    r = CliRunner().invoke(
        main,
        ["inspect", str(shard), "--frame", "2", "--plot", str(tmp_path / "p.png"), "--ply", str(tmp_path / "c.ply")],
    )
    assert r.exit_code == 0, r.output
    assert "left_forearm" in r.output and "Δrot°" in r.output
    assert_drawn_png(tmp_path / "p.png")
    assert (tmp_path / "c_flow.ply").exists()
    r = CliRunner().invoke(main, ["stats", str(shards), "--json", "--fidelity-pairs", "5"])
    st = json.loads(r.output)
    assert st["samples"] == {"test": 7, "train": 14}
    assert set(st["fidelity"]["solvers"]) == {"kinematic", "kabsch"}
    median = st["fidelity"]["solvers"]["kinematic"]["all"]["median"]
    assert FIDELITY_MEDIAN_MM / 1.5 <= median <= 1.5 * FIDELITY_MEDIAN_MM, median
    r = CliRunner().invoke(main, ["export", str(shards), str(tmp_path / "dj")])
    assert r.exit_code == 0
    (sample_file,) = (tmp_path / "dj").glob("*/train-sequence_0/frame_0.json")  # in train or held out for val
    sample = json.loads(sample_file.read_text())
    assert len(sample["pc1"][0]) == 6 and len(sample["gt_flow"]) == len(sample["pc1"])
    raw = np.load(synth_root / "train" / "sequence_0" / "radar" / "frame_0.npy")
    assert any(np.allclose(row, sample["pc1"][0]) for row in raw)  # the raw columns, velocity in 4


def test_in_memory_shards_read_the_same_samples(shard_dir):
    """Training reads its split decoded in memory; every field of every sample equals the HDF5 read."""

    disk, memory = ShardDataset(shard_dir), ShardDataset(shard_dir, in_memory=True)
    assert len(disk) == len(memory) > 0
    for i in range(len(disk)):
        a, b = disk[i], memory[i]
        assert a.keys() == b.keys()
        for k in a:
            assert np.array_equal(np.asarray(a[k]), np.asarray(b[k])), (i, k)
    assert all(f.memory is not None for f in memory._files.values())


def test_skinning_weight_parts(synth_root, tmp_path):
    weights = read_skin_weights(str(synth_root / MODEL_FILE))
    seq = MmBodyRoot(synth_root).sequences[0]
    by_weights = reference_vertex_parts(seq, weights)
    assert by_weights.shape == (weights.shape[0],)
    assert np.array_equal(by_weights, joint_part()[np.argmax(weights, axis=1)])
    mesh = seq.mesh(seq.frames[0])
    by_bone = vertex_parts(mesh.vertices, mesh.joints)
    assert 0.6 < np.mean(by_weights == by_bone) < 1.0  # two honest rules, mostly agreeing, not the same
    out = tmp_path / "skin"
    prepare(synth_root, out, PrepareConfig(body_model=str(synth_root / MODEL_FILE)), progress=False)
    plain = tmp_path / "plain"
    prepare(
        synth_root, plain, PrepareConfig(annotate=replace(PrepareConfig().annotate, solver="kabsch")), progress=False
    )
    ds = ShardDataset(out)
    assert ds.attrs().config["body_model"].endswith("SMPLX_PROCEDURAL.npz")
    assert len(ds) == len(ShardDataset(plain))


def test_json_split_file_picks_and_names_splits(synth_root, tmp_path):
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train/sequence_1": "val", "test/lab1/sequence_0": "heldout"}))
    out = tmp_path / "out"
    s = prepare(synth_root, out, PrepareConfig(split=str(split)), progress=False)
    assert sorted(q["sequence"] for q in s["sequences"]) == ["test/lab1/sequence_0", "train/sequence_1"]
    assert set(ShardDataset(out).samples[i]["split"] for i in range(len(ShardDataset(out)))) == {"val", "heldout"}
    assert (out / "val" / "train" / "sequence_1.h5").is_file()
    assert (out / "heldout" / "test" / "lab1" / "sequence_0.h5").is_file()


def _datasets(path):
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
        attrs = {k: v for k, v in f.attrs.items() if k != "created"}
    return out, attrs


def test_two_workers_write_what_one_writes(synth_root, tmp_path):
    prepare(synth_root, tmp_path / "one", PrepareConfig(), workers=1, progress=False)
    prepare(synth_root, tmp_path / "two", PrepareConfig(), workers=2, progress=False)
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*.h5"))
    assert files == sorted(p.relative_to(tmp_path / "two") for p in (tmp_path / "two").rglob("*.h5")) and files
    for rel in files:
        (a, aa), (b, ab) = _datasets(tmp_path / "one" / rel), _datasets(tmp_path / "two" / rel)
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
        assert {k: str(v) for k, v in aa.items()} == {k: str(v) for k, v in ab.items()}
    assert json.loads((tmp_path / "one" / "index.json").read_text()) == json.loads(
        (tmp_path / "two" / "index.json").read_text()
    )


def test_shard_attrs_read_back_with_their_one_set_of_defaults(tmp_path):
    path = tmp_path / "s.h5"
    frames = {0: {"points": np.zeros((2, 3)), "empty": False}}
    write_sequence_shard(path, frames, ShardAttrs(split="train", sequence="s", fps=30.0, part_names=("a", "b")))
    a = read_attrs(path)
    assert (a.split, a.sequence, a.fps, a.part_names, a.complete) == ("train", "s", 30.0, ("a", "b"), True)
    assert a.config is None and a.solver is None and a.skipped_frames == {}  # unset: the field's default
    with h5py.File(path, "a") as f:  # an older shard without fps, with a key this version does not know
        del f.attrs["fps"]
        f.attrs["from_the_future"] = 1
    assert read_attrs(path).fps is None
    with h5py.File(path, "a") as f:
        del f.attrs["sequence"]
    with pytest.raises(ShardError, match="s.h5: not a shard of this project .no file attribute sequence"):
        read_attrs(path)


#: The paper's protocol on the command line: for the tests of how prepare runs (its workers,
#: its files), where the rules do not matter and the rigid rule's speed does.
PAPER_FLAGS = ("--flow", "rigid", "--labels", "bone")


def _many_tiny_sequences(synth_root, raw, count: int, frames: int = 3):
    """A raw root of ``count`` train sequences of ``frames`` frames each, cut from the shared synthetic root."""
    src = synth_root / "train" / "sequence_0"
    link_body_model(synth_root, raw)
    for q in range(count):
        seq = raw / "train" / f"sequence_{q}"
        (seq / "radar").mkdir(parents=True)
        (seq / "mesh").mkdir()
        shutil.copy(src / "calib.txt", seq / "calib.txt")
        for k in range(frames):
            shutil.copy(src / "radar" / f"frame_{k}.npy", seq / "radar" / f"frame_{k}.npy")
            shutil.copy(src / "mesh" / f"frame_{k}.npz", seq / "mesh" / f"frame_{k}.npz")


@pytest.mark.slow
def test_two_workers_always_return_after_many_sequences(synth_root, tmp_path):
    """Many more sequences than workers (so that a worker pool with a per-worker task limit
    replaces its workers): every run of ``--workers 2`` returns and writes its index. A pool
    with ``maxtasksperchild``, whose workers die with their forking thread, hangs in
    ``Pool.terminate`` after the last sequence in most of these runs."""

    raw = tmp_path / "raw"
    _many_tiny_sequences(synth_root, raw, 24)
    for run in range(4):
        out = tmp_path / f"out{run}"
        cmd = [sys.executable, "-m", "mmflow_data.cli", "prepare", str(raw), str(out), "--workers", "2", *PAPER_FLAGS]
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
        except subprocess.TimeoutExpired:
            pytest.fail(f"run {run} of prepare --workers 2 did not return within 30 s")
        assert r.returncode == 0, r.stderr[-2000:]
        assert len(json.loads((out / "index.json").read_text())["samples"]) == 24 * 2


@pytest.mark.slow
def test_a_worker_that_dies_leaves_the_folder_unfinished_and_a_rerun_keeps_its_shards(
    synth_root, tmp_path, monkeypatch
):
    """A worker process that dies mid-run (here: ``os._exit`` in the last sequence) ends the
    run with one line and leaves the folder marked unfinished, with no index; the rerun
    keeps every shard finished before it (the same files) and indexes all of them."""

    import os

    import mmflow_data.prepare as prep
    from mmflow_data.errors import UserError
    from mmflow_data.shards import UNFINISHED_MARKER

    raw = tmp_path / "raw"
    _many_tiny_sequences(synth_root, raw, 12)
    for ext, sub in (("npy", "radar"), ("npz", "mesh")):  # the shortest sequence goes last
        (raw / "train" / "sequence_11" / sub / f"frame_2.{ext}").unlink()
    real = prep.prepare_sequence

    def dies_on_the_last(seq, *args):
        if seq.seq_id.endswith("sequence_11"):
            os._exit(3)
        return real(seq, *args)

    out = tmp_path / "out"
    monkeypatch.setattr(prep, "prepare_sequence", dies_on_the_last)  # the workers are forked: they see it
    with pytest.raises(UserError, match=r"a worker failed .*BrokenProcessPool.*; \d+ of 12 sequences were prepared"):
        prepare(raw, out, PrepareConfig(), workers=2, progress=False)
    assert (out / UNFINISHED_MARKER).is_file() and not (out / "index.json").exists()
    finished = {p.stem: (p.stat().st_ino, p.stat().st_mtime_ns) for p in out.rglob("*.h5")}
    assert "sequence_11" not in finished and len(finished) >= 9

    monkeypatch.setattr(prep, "prepare_sequence", real)
    prepare(raw, out, PrepareConfig(), workers=2, progress=False)
    kept = {p.stem: (p.stat().st_ino, p.stat().st_mtime_ns) for p in out.rglob("*.h5") if p.stem in finished}
    assert kept == finished
    indexed = {s["sequence"] for s in json.loads((out / "index.json").read_text())["samples"]}
    assert indexed == {f"train/{p.stem}" for p in out.rglob("*.h5")} and len(indexed) == 12
    assert not (out / UNFINISHED_MARKER).exists()


def test_a_rerun_redoes_a_kept_shard_whose_split_was_edited(synth_root, tmp_path):
    """An edited split attribute would move a train sequence into test through the index;
    the rerun finds the shard holds another split than it writes there, and redoes it."""
    out = tmp_path / "out"
    prepare(synth_root, out, PrepareConfig(), progress=False)
    shard = out / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r+") as f:
        f.attrs["split"] = "test"
    summary = prepare(synth_root, out, PrepareConfig(), progress=False)
    assert (
        "holds test/train/sequence_0, where this run writes train/train/sequence_0"
        in summary["redone"]["train/sequence_0"]
    )
    index = json.loads((out / "index.json").read_text())
    assert {s["split"] for s in index["samples"] if s["sequence"] == "train/sequence_0"} == {"train"}


@pytest.mark.parametrize("name", ["../elsewhere", "/tmp/absolute_split", "a/../../b"])
def test_split_names_cannot_leave_the_output_folder(synth_root, tmp_path, name):
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train/sequence_0": name}))
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["prepare", str(synth_root), str(out), "--split", str(split)])
    one_line_error(r, "split name", "relative")
    assert not (tmp_path / "elsewhere").exists() and not Path("/tmp/absolute_split").exists()
    assert not list(synth_root.rglob("*.h5")) and not list(synth_root.rglob("*.tmp"))


# ----------------------------------------------------------------------------- lost or wrong
def test_a_second_writer_is_refused_and_the_first_keeps_whole_shards(synth_root, tmp_path):
    out = tmp_path / "out"
    with OutputFolder(out, command="another prepare"):
        r = CliRunner().invoke(main, ["prepare", str(synth_root), str(out)])
        one_line_error(r, out, "in use by another prepare")
    CliRunner().invoke(main, ["prepare", str(synth_root), str(out)])
    assert all(redo_reason(p) is None for p in out.rglob("*.h5"))


@pytest.mark.slow
def test_two_prepare_processes_never_corrupt_a_shard(synth_root, tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "mmflow_data.cli", "prepare", str(synth_root), str(out)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=120) + (p.returncode,) for p in procs]
    codes = sorted(rc for *_, rc in results)
    assert codes in ([0, 0], [0, 2]), results  # both ran one after the other, or one was refused
    for _, err, rc in results:
        if rc == 2:
            assert "in use by mmflow prepare" in err and "Traceback" not in err
    shards = list(out.rglob("*.h5"))
    assert len(shards) == 3 and all(redo_reason(p) is None for p in shards)
    assert len(ShardDataset(out)) == 21 and not list(out.rglob("*.tmp"))


def test_nonfinite_radar_rows_are_dropped_and_counted(synth_root, tmp_path):
    raw = tmp_path / "raw"
    copy_sequence(synth_root, raw)
    f = raw / "train" / "sequence_0" / "radar" / "frame_2.npy"
    a = np.load(f)
    a[:5, 4] = np.inf
    a[5:8, 0] = np.nan
    np.save(f, a)
    r = CliRunner().invoke(main, ["validate", str(raw)])
    assert r.exit_code == 0 and "8 radar rows with NaN or inf" in r.output
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["prepare", str(raw), str(out)])
    assert r.exit_code == 0 and "dropped 8 radar rows" in r.output
    ds = ShardDataset(out)
    assert ds.attrs().nonfinite_rows_dropped == {"2": 8}
    for i in range(len(ds)):
        s = ds[i]
        assert all(np.isfinite(s[k]).all() for k in ("pc1", "pc2", "feat1", "feat2", "prior_doppler", "flow"))
        assert not set(s["raw_index"]) & set(range(8)) or s["k"] != 2


def test_prepare_redoes_shards_of_another_config_and_says_so(synth_root, own_shards):
    r = CliRunner().invoke(main, ["prepare", str(synth_root), str(own_shards), "--solver", "kabsch"])
    assert r.exit_code == 0 and r.output.count("made with another configuration") == 3
    assert ShardDataset(own_shards).attrs().solver == "kabsch"
    r = CliRunner().invoke(main, ["prepare", str(synth_root), str(own_shards), "--solver", "kabsch"])
    assert "kept 3 complete shards" in r.output


def test_a_split_file_naming_missing_sequences_is_an_error(synth_root, tmp_path):
    split = tmp_path / "s.json"
    split.write_text(json.dumps({"train/sequence_9": "train"}))
    one_line_error(
        CliRunner().invoke(main, ["prepare", str(synth_root), str(tmp_path / "o"), "--split", str(split)]),
        "train/sequence_9",
    )


@pytest.mark.parametrize(
    "opt,value,needle",
    [
        ("--radius-m", "nan", "--radius-m"),
        ("--fps", "0", "--fps"),
        ("--radius-m", "-1", "--radius-m"),
        ("--doppler-scale", "0", "all-zero Doppler prior"),
        ("--doppler-scale", "-2", "--doppler-scale"),
    ],
)
def test_bad_annotation_options(synth_root, tmp_path, opt, value, needle):
    one_line_error(CliRunner().invoke(main, ["prepare", str(synth_root), str(tmp_path / "o"), opt, value]), needle)


def test_a_sequence_without_readable_frames_gets_no_shard(synth_root, tmp_path):
    seq = copy_sequence(synth_root, tmp_path / "raw")
    for p in (seq / "radar").glob("*.npy"):
        p.write_bytes(b"broken")
    r = CliRunner().invoke(main, ["prepare", str(tmp_path / "raw"), str(tmp_path / "o")])
    assert r.exit_code == 0 and "no shard written: no readable frame" in r.output
    assert not list((tmp_path / "o").rglob("*.h5"))


#: SHA-256 over every dataset of the shards that the paper's protocol (nearest-bone labels,
#: rigid flow) makes of the shared synthetic root (``conftest.SMALL``): a change to any value
#: that protocol stores fails.
PAPER_SHARDS_SHA256 = "f722cbef9825eed2a26c56a50d0e84553092699b8fd6024ea21b7e6e80f7f179"


def shard_datasets_sha256(folder: Path) -> str:
    """SHA-256 of every dataset (name, dtype, shape, bytes) of every shard under ``folder``."""
    import hashlib

    digest = hashlib.sha256()
    for path in sorted(Path(folder).rglob("*.h5")):
        digest.update(str(path.relative_to(folder)).encode())
        with h5py.File(path, "r") as f:
            names = []
            f.visit(lambda n: names.append(n) if isinstance(f[n], h5py.Dataset) else None)
            for n in sorted(names):
                a = np.ascontiguousarray(f[n][()])
                for part in (n.encode(), str(a.dtype).encode(), str(a.shape).encode(), a.tobytes()):
                    digest.update(part)
    return digest.hexdigest()


def test_the_papers_protocol_reproduces_its_shards_byte_for_byte(paper_shard_dir):
    assert shard_datasets_sha256(paper_shard_dir) == PAPER_SHARDS_SHA256
    attrs = read_attrs(next(paper_shard_dir.rglob("*.h5")))
    assert (attrs.flow_rule, attrs.label_rule) == ("rigid", "bone")


def test_the_default_rules_are_the_surface_rules_and_say_so(shard_dir, paper_shard_dir):
    shard = next(shard_dir.rglob("*.h5"))
    attrs = read_attrs(shard)
    assert (attrs.flow_rule, attrs.label_rule) == ("surface", "surface") and attrs.config["body_model"]
    paper = paper_shard_dir / shard.relative_to(shard_dir)
    with h5py.File(shard) as f, h5py.File(paper) as g:
        assert np.array_equal(f["points"][()], g["points"][()])  # the same crop
        assert not np.array_equal(f["flow"][()], g["flow"][()]) and not np.array_equal(f["part"][()], g["part"][()])
    sample = ShardDataset(shard_dir)[0]
    assert sample["flow_valid"].all() and (sample["gt_error_bound_m"] > 0).all()


def test_the_surface_rule_without_a_body_model_is_one_line(synth_root, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(synth_root / "train" / "sequence_0", raw / "train" / "sequence_0")  # no body_model/
    one_line_error(
        CliRunner().invoke(main, ["prepare", str(raw), str(tmp_path / "o")]), "--body-model", "--labels bone"
    )
    assert not (tmp_path / "o").exists()
    r = CliRunner().invoke(main, ["prepare", str(raw), str(tmp_path / "p"), "--flow", "rigid", "--labels", "bone"])
    assert r.exit_code == 0, r.output


def test_a_config_stored_before_the_rules_existed_reads_as_the_papers():
    from mmflow_data.prepare import config_from_dict

    cfg = config_from_dict({"annotate": {"radius_m": 0.15, "solver": "kinematic"}, "fps": 30.0})
    assert (cfg.annotate.flow, cfg.annotate.labels) == ("rigid", "bone")


def test_a_doppler_that_no_surface_matches_is_warned_of(synth_root, tmp_path):
    """With the wrong Doppler sign most cells see no surface moving as their Doppler says:
    prepare says so and what to check; with the right one it says nothing."""
    right = CliRunner().invoke(main, ["prepare", str(synth_root), str(tmp_path / "right")])
    wrong = CliRunner().invoke(main, ["prepare", str(synth_root), str(tmp_path / "wrong"), "--doppler-sign", "-1"])
    assert right.exit_code == wrong.exit_code == 0, wrong.output
    assert "warning" not in right.output and "--doppler-sign" in wrong.output and "warning: only" in wrong.output
    summary = json.loads((tmp_path / "right" / "prepare_summary.json").read_text())
    assert all(q["surface_share"] > 0.9 for q in summary["sequences"])
