"""mmflow_data.export and its manifest: formats in and out, checked the way the other
projects' own loaders read them."""

import ast
import json
import pickle
import re
import shutil
import subprocess
from pathlib import Path

import h5py
import numpy as np
import open3d as o3d
import pytest
from click.testing import CliRunner

from mmflow_data.cli import main as mm
from mmflow_data.errors import UserError
from mmflow_data.export import MILLIFLOW_LABEL_OF, PARTITIONS, TO_OSF_AXES, ExportConfig, carve_val, export
from mmflow_data.milliflow import LABEL_NAMES, import_milliflow, sample_index
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.shards import ALL_FIELDS, FRAME_TABLE, SCHEMA_VERSION, ShardDataset, read_attrs
from mmflow_data.skeleton import COARSE_NAMES
from tests.conftest import copy_raw_root, one_line_error


@pytest.fixture
def shards_with_invalid(own_shards):
    """Shards in which some points of train/sequence_0 have no valid ground truth."""
    out = own_shards
    with h5py.File(out / "train" / "train" / "sequence_0.h5", "r+") as f:
        valid = f["flow_valid"][:]
        valid[::5] = False
        f["flow_valid"][:] = valid
    return out


def diff_loader(root: Path, partition: str) -> list[Path]:
    """What the DiFF authors' dataset sees: folders directly under root/partition, then
    the *.json files one level down, each sorted by the number after the first '_'."""
    base = root / partition
    return [
        j
        for d in sorted(p for p in base.iterdir() if p.is_dir())
        for j in sorted(d.glob("*.json"), key=lambda x: int(x.name.split("_")[1].split(".")[0]))
    ]


def run_export(shards, dest, **options) -> dict:
    return export(shards, dest, ExportConfig(**options), progress=False)


def test_diff_json_has_train_val_test_as_its_config_expects(shards_with_invalid, tmp_path):
    dest = tmp_path / "dj"
    m = run_export(shards_with_invalid, dest)
    ds = ShardDataset(shards_with_invalid)
    split_of = {s["sequence"]: s["split"] for s in ds.samples}
    val = m["partition_rule"]["val_sequences"]
    assert len(val) == 1 and all(split_of[q] == "train" for q in val)  # held out from train, never test
    seen = {}
    for part in PARTITIONS:  # their shipped config.yaml trains on train, validates on val each epoch, tests on test
        files = diff_loader(dest, part)
        assert files and m["partitions"][part]["samples"] == len(files)
        seen[part] = {f.parent.name for f in files}
        for f in files:
            sample = json.loads(f.read_text())
            assert np.array(sample["pc1"]).shape[1] == 6 and len(sample["pc1"]) == len(sample["gt_flow"]) > 0
    assert seen["val"] == {q.replace("/", "-") for q in val} and not seen["val"] & seen["train"]
    assert (
        m["left_out"]["points_without_valid_ground_truth"]
        == sum(e["points_left_out"] for e in m["partitions"].values())
        > 0
    )
    by_name = {(s["sequence"].replace("/", "-"), s["k"]): i for i, s in enumerate(ds.samples)}
    for f in diff_loader(dest, "train") + diff_loader(dest, "val") + diff_loader(dest, "test"):
        sample = json.loads(f.read_text())
        s = ds[by_name[(f.parent.name, int(f.stem.split("_")[1]))]]
        ok = s["flow_valid"]
        assert len(sample["pc1"]) == len(sample["gt_flow"]) == int(ok.sum())
        assert np.allclose(sample["gt_flow"], s["flow"][ok], atol=1e-7)
        assert np.allclose(np.array(sample["pc1"])[:, 4], s["feat1"][ok, 0])  # Doppler in column 4
        assert len(sample["pc2"]) == len(s["pc2"])
    keep = tmp_path / "keep"
    m = run_export(shards_with_invalid, keep, keep_invalid=True)
    assert m["left_out"]["points_without_valid_ground_truth"] == 0
    first = ds[by_name[("train-sequence_0", 0)]]
    part = "val" if "train/sequence_0" in m["partition_rule"]["val_sequences"] else "train"
    s0 = json.loads((keep / part / "train-sequence_0" / "frame_0.json").read_text())
    assert len(s0["pc1"]) == len(first["pc1"]) and np.allclose(np.array(s0["gt_flow"])[::5], 0.0)


def test_val_is_carved_by_a_seeded_rule_from_train_only():
    seqs = [f"train/sequence_{i}" for i in range(20)]
    a = carve_val(seqs, 0.1, 0)
    assert a == carve_val(list(reversed(seqs)), 0.1, 0) and len(a) == 2 and set(a) <= set(seqs)
    assert carve_val(seqs, 0.1, 1) != a and carve_val(seqs, 0.0, 0) == []
    assert len(carve_val(seqs[:2], 0.9, 0)) == 1  # at least one sequence stays in train
    with pytest.raises(UserError, match="--val-fraction 0"):
        carve_val(seqs[:1], 0.1, 0)
    with pytest.raises(UserError, match=r"\[0, 1\)"):
        carve_val(seqs, 1.0, 0)


def test_partition_names_are_checked(shard_dir, tmp_path):
    r = CliRunner().invoke(mm, ["export", str(shard_dir), str(tmp_path / "a"), "--partition", "test=val"])
    assert r.exit_code == 2 and "test and val" in r.output and "folder 'val'" in r.output
    r = CliRunner().invoke(mm, ["export", str(shard_dir), str(tmp_path / "b"), "--partition", "tset=val"])
    assert r.exit_code == 2 and "no partition 'tset'" in r.output
    r = CliRunner().invoke(mm, ["export", str(shard_dir), str(tmp_path / "c"), "--partition", "test"])
    assert r.exit_code == 2 and "SPLIT=NAME" in r.output
    assert not (tmp_path / "a").exists() or not any((tmp_path / "a").glob("*/*"))


def test_export_never_writes_around_its_input(shard_dir, tmp_path):
    index = (shard_dir / "index.json").read_bytes()
    for dest in (shard_dir, shard_dir / "inside", shard_dir.parent):
        r = CliRunner().invoke(mm, ["export", str(shard_dir), str(dest), "--overwrite"])
        assert r.exit_code == 2 and "refusing to" in r.output and str(shard_dir) in r.output
    assert (shard_dir / "index.json").read_bytes() == index and not (shard_dir / "inside").exists()


def _milliflow_tree(root: Path, names: list[str]) -> None:
    rng = np.random.default_rng(0)
    clip = root / "train" / "p1" / "walk"
    clip.mkdir(parents=True)
    for name in names:
        pc1 = np.column_stack([rng.normal(size=(10, 3)) + [0, 2, 0], rng.random(10), np.arange(10) % 5])
        pc2 = np.column_stack([rng.normal(size=(12, 3)) + [0, 2, 0], rng.random(12)])
        (clip / name).write_text(
            json.dumps({"pc1": pc1.tolist(), "pc2": pc2.tolist(), "gt": (pc1[:, :3] + 0.01).tolist()})
        )


def test_milliflow_bare_numbers_and_its_own_label_names(tmp_path):
    _milliflow_tree(tmp_path / "mf", ["10.json", "2.json", "0.json", "1.json", "notes.json"])
    assert [sample_index(Path(n)) for n in ("3.json", "a_7.json", "x-12.json", "notes.json")] == [3, 7, 12, None]
    s = import_milliflow(tmp_path / "mf", tmp_path / "out", progress=False)
    (clip,) = s["clips"]
    assert clip["samples"] == 4 and list(clip["skipped"]) == ["notes.json"]
    ds = ShardDataset(tmp_path / "out")
    names = [ds.samples[i]["k"] for i in range(len(ds))]
    shard = next((tmp_path / "out").rglob("*.h5"))
    with h5py.File(shard, "r") as f:
        assert [n.decode() for n in f["frames/name"][()][::2]] == ["0", "1", "2", "10"]  # numeric order
        assert [x.decode() if isinstance(x, bytes) else x for x in f.attrs["label_names"]] == list(LABEL_NAMES)
    assert names == [0, 2, 4, 6]
    assert np.array_equal(ds[0]["part_coarse"], np.arange(10) % 5)
    r = CliRunner().invoke(mm, ["stats", str(tmp_path / "out")])
    assert "points per label: r_arm 8, l_arm 8, r_leg 8, l_leg 8, body 8" in r.output
    r = CliRunner().invoke(mm, ["inspect", str(shard), "--frame", "0"])
    assert r.exit_code == 0 and all(n in r.output for n in LABEL_NAMES)


def test_shards_describe_themselves(shard_dir):
    shard = next(shard_dir.rglob("*.h5"))
    with h5py.File(shard, "r") as f:
        assert f.attrs["schema_version"] == SCHEMA_VERSION and "offset[f]:frames/offset[f+1]" in f.attrs["layout"]
        assert f.attrs["part_names"].dtype.kind == "O" and "left_forearm" in [
            x.decode() if isinstance(x, bytes) else x for x in f.attrs["part_names"]
        ]
        for name, fld in ALL_FIELDS.items():
            if name in f:
                assert f[name].attrs["units"] == fld.units and f[name].attrs["description"] == fld.description
                assert ("frame" in f[name].attrs) == fld.in_radar_frame
        for name in f["frames"]:
            if name != "present":
                assert f["frames"][name].attrs["description"] == FRAME_TABLE[name].description
        missing = []
        f.visititems(
            lambda n, o: (
                missing.append(n)
                if isinstance(o, h5py.Dataset) and not {"units", "description"} <= set(o.attrs)
                else None
            )
        )
        assert not missing
        assert all(name in f for name in ("points", "flow", "part_transforms"))
    assert read_attrs(shard).coarse_names[0] == "head"
    if shutil.which("h5dump"):
        text = subprocess.run(["h5dump", "-H", str(shard)], capture_output=True, text=True).stdout
        assert text.count('ATTRIBUTE "units"') >= len([n for n in ALL_FIELDS if n in text])


def osf_loader(directory: Path):
    """Frame pairs as OpenSceneFlow's HDF5Dataset serves them: the index in order, each
    scene's first and last frame by comparing key strings, frame i paired with index i+1
    unless i is its scene's last."""
    index = pickle.loads((directory / "index_total.pkl").read_bytes())
    bounds = {}
    for i, (scene, ts) in enumerate(index):
        b = bounds.setdefault(scene, {"min": ts, "max": ts, "min_i": i, "max_i": i})
        if ts < b["min"]:
            b.update(min=ts, min_i=i)
        if ts > b["max"]:
            b.update(max=ts, max_i=i)
    for i, (scene, ts) in enumerate(index):
        if i >= bounds[scene]["max_i"]:
            continue
        with h5py.File(directory / f"{scene}.h5", "r") as f:
            nxt = str(index[i + 1][1])
            g = f[str(ts)]
            yield scene, ts, g["lidar"][:][:, :3], f[nxt]["lidar"][:][:, :3], g["flow"][:], g["flow_is_valid"][:]


@pytest.mark.slow
def test_opensceneflow_export_as_its_loader_reads_it(shards_with_invalid, tmp_path):
    dest = tmp_path / "osf"
    r = CliRunner().invoke(
        mm,
        [
            "export",
            str(shards_with_invalid),
            str(dest),
            "--format",
            "opensceneflow",
            "--partition",
            "test=val",
            "--val-fraction",
            "0",
        ],
    )  # their eval.py scores 'val'
    assert r.exit_code == 0, r.output
    ds = ShardDataset(shards_with_invalid)
    manifest = json.loads((dest / "manifest.json").read_text())
    assert sorted(p.name for p in dest.iterdir() if p.is_dir()) == ["train", "val"]
    assert "EPE_FS / 3" in manifest["their_scoring"] and "EPE_FS / 3" in (dest / "README.md").read_text()
    for split, folder in (("train", "train"), ("test", "val")):
        d = dest / folder
        floats = []
        for h5 in d.glob("*.h5"):
            with h5py.File(h5, "r") as f:
                f.visititems(
                    lambda n, o: (
                        floats.append((n, o.dtype)) if isinstance(o, h5py.Dataset) and o.dtype.kind == "f" else None
                    )
                )
        assert floats and all(dt == np.float32 for _, dt in floats), {dt for _, dt in floats}  # as their extractors
        assert pickle.loads((d / "index_eval.pkl").read_bytes()) == pickle.loads((d / "index_flow.pkl").read_bytes())
        assert manifest["partitions"][folder]["samples"] == len(pickle.loads((d / "index_flow.pkl").read_bytes()))
        speed = manifest["partitions"][folder]["flow_speed"]
        assert 0 < speed["p50_mm_per_frame"] <= speed["p90_mm_per_frame"] and speed["their_threshold_at_this_rate_mm"]
        flows = []
        for h5 in d.glob("*.h5"):
            with h5py.File(h5, "r") as f:
                flows += [f[k]["flow"][:][f[k]["flow_is_valid"][:]] for k in f if "flow" in f[k]]
        length_m = np.linalg.norm(np.concatenate(flows), axis=1)
        # the shares past their two literal thresholds, as their V1 and V2 metrics split the points
        assert speed["v1_dynamic_share"] == pytest.approx(np.mean(length_m >= 0.05), abs=1e-6)
        assert speed["v2_dynamic_share"] == pytest.approx(np.mean(length_m >= 0.04), abs=1e-6)
        keys_per_scene = {}
        for scene, ts in pickle.loads((d / "index_total.pkl").read_bytes()):
            assert "/" not in scene and "." not in scene and isinstance(ts, str)
            keys_per_scene.setdefault(scene, []).append(ts)
        for scene, keys in keys_per_scene.items():
            with h5py.File(d / f"{scene}.h5", "r") as f:
                assert sorted(f.keys()) == sorted(keys, key=int) == keys  # string order is numeric order
        pairs = list(osf_loader(d))
        want = {(s["sequence"], s["k"]): i for i, s in enumerate(ds.samples) if s["split"] == split}
        assert len(pairs) == len(want)
        flows = pickle.loads((d / "index_flow.pkl").read_bytes())
        assert len(flows) == len(want)
        seq_of = {s["sequence"].replace("/", "-"): s["sequence"] for s in ds.samples}
        for scene, ts, pc0, pc1, flow, valid in pairs:
            sequence = seq_of[scene.rsplit("-k", 1)[0]]
            i = want[(sequence, round(int(ts) * ds.attrs(want[(sequence, 0)]).fps / 1e9))]
            s = ds[i]
            assert np.allclose(pc0, s["pc1"] @ TO_OSF_AXES.T, atol=1e-6)
            assert np.allclose(pc1, s["pc2"] @ TO_OSF_AXES.T, atol=1e-6)
            assert np.array_equal(valid, s["flow_valid"])
            assert np.allclose(flow @ TO_OSF_AXES, np.where(s["flow_valid"][:, None], s["flow"], 0.0), atol=1e-7)


def test_ply_files_read_back_in_open3d(shard_dir, tmp_path):

    shard = shard_dir / "train" / "train" / "sequence_0.h5"
    r = CliRunner().invoke(mm, ["inspect", str(shard), "--frame", "2", "--ply", str(tmp_path / "c.ply")])
    assert r.exit_code == 0, r.output
    pc = o3d.io.read_point_cloud(str(tmp_path / "c.ply"))
    ls = o3d.io.read_line_set(str(tmp_path / "c_flow.ply"))
    n = len(pc.points)
    assert n > 0 and pc.has_colors() and len(ls.lines) == n and len(ls.points) == 2 * n


def _milliflow_release(root: Path) -> None:
    """A tiny release: train (with the loss-mask column), val and test clips."""
    rng = np.random.default_rng(1)
    for split, person, clip, names in (
        ("train", "p1", "walk", ["sample_0.json", "sample_1.json", "sample_10.json"]),
        ("val", "p2", "arm", ["0.json", "1.json"]),
        ("test", "p3", "leg", ["a-3.json"]),
    ):
        (root / split / person / clip).mkdir(parents=True)
        for name in names:
            n = int(rng.integers(5, 12))
            pc1 = np.column_stack([rng.normal(size=(n, 3)) + [0, 2, 0], rng.random(n), rng.integers(0, 5, n)])
            if split == "train":
                pc1 = np.column_stack([pc1, rng.random(n) < 0.3])
            pc2 = np.column_stack([rng.normal(size=(n + 2, 3)) + [0, 2, 0], rng.random(n + 2)])
            gt = pc1[:, :3] + rng.normal(scale=0.01, size=(n, 3))
            (root / split / person / clip / name).write_text(
                json.dumps({"pc1": pc1.tolist(), "pc2": pc2.tolist(), "gt": gt.tolist()})
            )


def milliflow_loader(root: Path, partition: str) -> list[Path]:
    """What milliFlow's ClipDataset (and the DiFF authors' milliFlow loader) see: every entry
    of root/partition is a person folder, each of its entries a clip folder, each entry of
    a clip a sample, ordered by the text after the last '_' then the last '-', up to the
    first '.', read as a Python number literal."""
    out = []
    for person in (root / partition).iterdir():
        for clip in person.iterdir():
            names = [p.name for p in clip.iterdir()]
            keys = [ast.literal_eval(x.split("_")[-1].split("-")[-1].split(".")[0]) for x in names]
            out += [clip / n for _, n in sorted(zip(keys, names))]
    return out


def shard_fields(out: Path) -> dict:
    """Every dataset and frame-table entry of every shard of a folder, by sequence."""
    fields = {}
    for h5 in sorted(out.rglob("*.h5")):
        with h5py.File(h5, "r") as f:
            seq = f.attrs["sequence"]
            f.visititems(lambda n, o: fields.__setitem__((seq, n), o[()]) if isinstance(o, h5py.Dataset) else None)
    return fields


def test_milliflow_layout_round_trips_through_import(tmp_path):
    _milliflow_release(tmp_path / "mf")
    import_milliflow(tmp_path / "mf", tmp_path / "a", progress=False)
    m = run_export(tmp_path / "a", tmp_path / "exp", fmt="milliflow")
    assert m["partition_rule"]["val"] == "the source's own val split"
    assert "ClipDataset(args" in m["loader"] and "args.eval = True" in m["loader"]  # their training mode fails
    for part, n in (("train", 3), ("val", 2), ("test", 1)):
        files = milliflow_loader(tmp_path / "exp", part)
        assert len(files) == n == m["partitions"][part]["samples"]
        for f in files:
            d = json.loads(f.read_text())
            assert set(d) == {"pc1", "pc2", "gt"} and np.array(d["pc1"]).shape[1] == 6
    assert [f.name for f in milliflow_loader(tmp_path / "exp", "train")] == [
        "sample_0.json",
        "sample_1.json",
        "sample_10.json",
    ]
    import_milliflow(tmp_path / "exp", tmp_path / "b", progress=False)
    a, b = shard_fields(tmp_path / "a"), shard_fields(tmp_path / "b")
    assert sorted(a) == sorted(b)
    for key in a:
        assert np.array_equal(a[key], b[key]), key
    assert ShardDataset(tmp_path / "a").samples == ShardDataset(tmp_path / "b").samples


def test_radar_shards_in_milliflow_layout(shard_dir, tmp_path):
    r = CliRunner().invoke(mm, ["export", str(shard_dir), str(tmp_path / "exp"), "--format", "milliflow"])
    assert r.exit_code == 0, r.output
    assert r.output.count("no Doppler column") == 1  # said once, in words
    m = json.loads((tmp_path / "exp" / "manifest.json").read_text())
    assert any("no Doppler column" in n for n in m["notes"])
    ds = ShardDataset(shard_dir)
    by_key = {(s["sequence"].replace("/", "-"), s["k"]): i for i, s in enumerate(ds.samples)}
    total = 0
    for part in PARTITIONS:
        files = milliflow_loader(tmp_path / "exp", part)
        total += len(files)
        assert len(files) == m["partitions"][part]["samples"]
        for f in files:
            d = json.loads(f.read_text())
            s = ds[by_key[(f.parent.parent.name, int(f.stem.split("_")[1]))]]
            pc1 = np.array(d["pc1"])
            assert np.array_equal(pc1[:, 5] == 0, s["flow_valid"])
            assert np.allclose(
                np.array(d["gt"]) - pc1[:, :3], np.where(s["flow_valid"][:, None], s["flow"], 0), atol=1e-7
            )
            coarse = [COARSE_NAMES[c] for c in s["part_coarse"]]
            assert [LABEL_NAMES[int(x)] for x in pc1[:, 4]] == [MILLIFLOW_LABEL_OF[c] for c in coarse]
    assert total == len(ds)


def test_no_doppler_export_says_so_once(tmp_path):
    _milliflow_release(tmp_path / "mf")
    import_milliflow(tmp_path / "mf", tmp_path / "a", progress=False)
    for fmt, column in (("diff-json", "column 4"), ("opensceneflow", "lidar column 3")):
        r = CliRunner().invoke(mm, ["export", str(tmp_path / "a"), str(tmp_path / fmt), "--format", fmt])
        assert r.exit_code == 0, r.output
        notes = re.findall(r"note: ([^\n]*)", r.output)
        assert len(notes) == 1 and column in notes[0] and "no measured Doppler" in notes[0]
        m = json.loads((tmp_path / fmt / "manifest.json").read_text())
        assert m["notes"] == notes and not m["source"]["has_doppler"]
        assert m["source"]["ground_truth_rules"] == ["the milliflow source's own flow and labels"]
        assert "no measured Doppler" in (tmp_path / fmt / "README.md").read_text()


@pytest.mark.parametrize("fmt", ["diff-json", "opensceneflow", "milliflow"])
def test_manifest_counts_what_was_written(shard_dir, tmp_path, fmt):
    dest = tmp_path / fmt
    m = run_export(shard_dir, dest, fmt=fmt)
    for part, entry in m["partitions"].items():
        if fmt == "opensceneflow":
            written = len(pickle.loads((dest / part / "index_flow.pkl").read_bytes()))
            points = 0
            for scene, ts in pickle.loads((dest / part / "index_flow.pkl").read_bytes()):
                with h5py.File(dest / part / f"{scene}.h5", "r") as f:
                    points += len(f[ts]["flow"])
        else:
            files = list((dest / part).rglob("*.json"))
            written, points = len(files), sum(len(json.loads(f.read_text())["pc1"]) for f in files)
        assert (entry["samples"], entry["points"]) == (written, points) and written > 0
    assert sum(e["samples"] for e in m["partitions"].values()) == len(ShardDataset(shard_dir))
    assert json.loads((dest / "manifest.json").read_text())["partitions"] == m["partitions"]
    assert m["loader"] and m["axes"] and m["units"] and str(shard_dir) in (dest / "README.md").read_text()
    assert m["source"]["ground_truth_rules"] == ["flow surface, labels surface"]  # the shards' rules, said
    assert "Ground truth: flow surface, labels surface." in (dest / "README.md").read_text()


def test_a_partition_given_twice_is_refused(own_shards, tmp_path):
    args = ["export", str(own_shards), str(tmp_path / "e"), "--format", "diff-json"]
    r = CliRunner().invoke(mm, [*args, "--partition", "test=a", "--partition", "test=b"])
    assert r.exit_code == 2 and "'test' is given more than once (test=a, test=b)" in r.output, r.output
    assert not (tmp_path / "e").exists() or not any((tmp_path / "e").iterdir())


def _rename_sequences(shards, names: dict[str, str]) -> None:
    """Give the train shards' sequences other ids, in their files and in the index alike."""
    import h5py

    index = json.loads((shards / "index.json").read_text())
    for sample in index["samples"]:
        sample["sequence"] = names.get(sample["sequence"], sample["sequence"])
    (shards / "index.json").write_text(json.dumps(index))
    for shard in shards.rglob("*.h5"):
        with h5py.File(shard, "r+") as f:
            f.attrs["sequence"] = names.get(str(f.attrs["sequence"]), str(f.attrs["sequence"]))


@pytest.mark.parametrize(
    "fmt,first,second,name", [("diff-json", "a-b/c", "a/b-c", "a-b-c"), ("opensceneflow", "a.b/c", "a_b/c", "a_b-c")]
)
def test_an_export_never_merges_two_sequences_into_one_name(own_shards, tmp_path, fmt, first, second, name):
    _rename_sequences(own_shards, {"train/sequence_0": first, "train/sequence_1": second})
    r = CliRunner().invoke(mm, ["export", str(own_shards), str(tmp_path / "e"), "--format", fmt, "--val-fraction", "0"])
    assert r.exit_code == 2 and f"sequences '{first}' and '{second}' would both be written as '{name}'" in r.output, (
        r.output
    )


# ----------------------------------------------------------------------------- messages, not tracebacks
def test_export_errors(own_shards, tmp_path):
    one_line_error(CliRunner().invoke(mm, ["export", str(tmp_path), str(tmp_path / "d")]), "index.json")
    shard = own_shards / "train" / "train" / "sequence_1.h5"
    moved = shard.with_name("away.bin")
    shard.rename(moved)
    one_line_error(CliRunner().invoke(mm, ["export", str(own_shards), str(tmp_path / "d0")]), "sequence_1.h5")
    moved.rename(shard)
    dest_file = tmp_path / "dest.txt"
    dest_file.write_text("x")
    r = CliRunner().invoke(mm, ["export", str(own_shards), str(dest_file)])
    assert r.exit_code == 2 and "Traceback" not in r.output
    (own_shards / "index.json").write_text("{not json")
    one_line_error(CliRunner().invoke(mm, ["export", str(own_shards), str(tmp_path / "d2")]), "not valid JSON")


def test_export_refuses_a_non_empty_destination(own_shards, tmp_path):
    dest = tmp_path / "d"
    dest.mkdir()
    (dest / "mine.txt").write_text("keep me")
    one_line_error(CliRunner().invoke(mm, ["export", str(own_shards), str(dest)]), "not empty", "--overwrite")
    assert (dest / "mine.txt").read_text() == "keep me"
    assert CliRunner().invoke(mm, ["export", str(own_shards), str(dest), "--overwrite"]).exit_code == 0


def test_export_refuses_raw_rows_that_changed_since_prepare(synth_root, tmp_path):
    raw = copy_raw_root(synth_root, tmp_path / "raw")
    out = tmp_path / "shards"
    prepare(raw, out, PrepareConfig(), progress=False)
    f = raw / "train" / "sequence_0" / "radar" / "frame_0.npy"
    a = np.load(f)
    np.save(f, a[::-1].copy())  # the same file name, its rows in another order
    one_line_error(
        CliRunner().invoke(mm, ["export", str(out), str(tmp_path / "dj")]),
        "frame_0.npy",
        "no longer hold the shard's points",
        "--from-shards",
    )
    r = CliRunner().invoke(mm, ["export", str(out), str(tmp_path / "dj2"), "--from-shards"])
    assert r.exit_code == 0, r.output


def test_attributes_that_cannot_be_exported(own_shards, tmp_path):
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r+") as f:
        f.attrs["source_path"] = "/"
    r = CliRunner().invoke(mm, ["export", str(own_shards), str(tmp_path / "dj")])
    assert r.exit_code == 0, r.output  # no raw source to reread: the shard's own columns
    with h5py.File(shard, "r+") as f:
        f.attrs["fps"] = 0.0
    one_line_error(
        CliRunner().invoke(mm, ["export", str(own_shards), str(tmp_path / "osf"), "--format", "opensceneflow"]),
        "fps = 0",
        "sequence_0.h5",
    )
