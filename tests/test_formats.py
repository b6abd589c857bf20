"""Formats in and out, checked the way the other projects' own loaders read them."""
import json
import pickle
import shutil
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from mmflow_data.cli import main as mm
from mmflow_data.export import TO_OSF_AXES, export_diff_json
from mmflow_data.milliflow import LABEL_NAMES, import_milliflow, sample_index
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.shards import ALL_FIELDS, FRAME_TABLE, SCHEMA_VERSION, ShardDataset, read_attrs


@pytest.fixture
def shards_with_invalid(synth_root, tmp_path):
    """Shards in which some points of train/sequence_0 have no valid ground truth."""
    out = tmp_path / "shards"
    prepare(synth_root, out, PrepareConfig(), progress=False)
    with h5py.File(out / "train" / "train" / "sequence_0.h5", "r+") as f:
        valid = f["flow_valid"][:]
        valid[::5] = False
        f["flow_valid"][:] = valid
    return out


def diff_loader(root: Path, partition: str) -> list[Path]:
    """What the DiFF authors' dataset sees: folders directly under root/partition, then
    the *.json files one level down."""
    base = root / partition
    return [j for d in sorted(p for p in base.iterdir() if p.is_dir()) for j in sorted(d.glob("*.json"))]


def test_diff_json_is_found_by_its_loader_without_invalid_points(shards_with_invalid, tmp_path):
    dest = tmp_path / "dj"
    r = export_diff_json(shards_with_invalid, dest, progress=False)
    ds = ShardDataset(shards_with_invalid)
    for part in ("train", "test"):
        files = diff_loader(dest, part)
        assert len(files) == sum(1 for s in ds.samples if s["split"] == part) > 0
    assert r["points_left_out"] > 0
    by_name = {(s["sequence"].replace("/", "-"), s["k"]): i for i, s in enumerate(ds.samples)}
    for f in diff_loader(dest, "train") + diff_loader(dest, "test"):
        sample = json.loads(f.read_text())
        s = ds[by_name[(f.parent.name, int(f.stem.split("_")[1]))]]
        ok = s["flow_valid"]
        assert len(sample["pc1"]) == len(sample["gt_flow"]) == int(ok.sum())
        assert np.allclose(sample["gt_flow"], s["flow"][ok], atol=1e-7)
        assert np.allclose(np.array(sample["pc1"])[:, 4], s["feat1"][ok, 0])  # Doppler in column 4
        assert len(sample["pc2"]) == len(s["pc2"])
    keep = tmp_path / "keep"
    r = export_diff_json(shards_with_invalid, keep, keep_invalid=True, progress=False)
    assert r["points_left_out"] == 0
    s0 = json.loads((keep / "train" / "train-sequence_0" / "frame_0.json").read_text())
    first = ds[by_name[("train-sequence_0", 0)]]
    assert len(s0["pc1"]) == len(first["pc1"]) and np.allclose(np.array(s0["gt_flow"])[::5], 0.0)


def _milliflow_tree(root: Path, names: list[str]) -> None:
    rng = np.random.default_rng(0)
    clip = root / "train" / "p1" / "walk"
    clip.mkdir(parents=True)
    for name in names:
        pc1 = np.column_stack([rng.normal(size=(10, 3)) + [0, 2, 0], rng.random(10), np.arange(10) % 5])
        pc2 = np.column_stack([rng.normal(size=(12, 3)) + [0, 2, 0], rng.random(12)])
        (clip / name).write_text(json.dumps({"pc1": pc1.tolist(), "pc2": pc2.tolist(),
                                             "gt": (pc1[:, :3] + 0.01).tolist()}))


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
            x.decode() if isinstance(x, bytes) else x for x in f.attrs["part_names"]]
        for name, fld in ALL_FIELDS.items():
            if name in f:
                assert f[name].attrs["units"] == fld.units and f[name].attrs["description"] == fld.description
                assert ("frame" in f[name].attrs) == fld.in_radar_frame
        for name in f["frames"]:
            if name != "present":
                assert f["frames"][name].attrs["description"] == FRAME_TABLE[name].description
        missing = []
        f.visititems(lambda n, o: missing.append(n) if isinstance(o, h5py.Dataset) and not {
            "units", "description"} <= set(o.attrs) else None)
        assert not missing
        assert all(name in f for name in ("points", "flow", "part_transforms"))
    assert read_attrs(shard)["coarse_names"][0] == "head"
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


def test_opensceneflow_export_as_its_loader_reads_it(shards_with_invalid, tmp_path):
    dest = tmp_path / "osf"
    r = CliRunner().invoke(mm, ["export", str(shards_with_invalid), str(dest), "--format", "opensceneflow"])
    assert r.exit_code == 0, r.output
    ds = ShardDataset(shards_with_invalid)
    for split in ("train", "test"):
        d = dest / split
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
            i = want[(sequence, round(int(ts) * ds.attrs(want[(sequence, 0)])["fps"] / 1e9))]
            s = ds[i]
            assert np.allclose(pc0, s["pc1"] @ TO_OSF_AXES.T, atol=1e-6)
            assert np.allclose(pc1, s["pc2"] @ TO_OSF_AXES.T, atol=1e-6)
            assert np.array_equal(valid, s["flow_valid"])
            assert np.allclose(flow @ TO_OSF_AXES, np.where(s["flow_valid"][:, None], s["flow"], 0.0), atol=1e-7)


def test_ply_files_read_back_in_open3d(shard_dir, tmp_path):
    import open3d as o3d

    shard = shard_dir / "train" / "train" / "sequence_0.h5"
    r = CliRunner().invoke(mm, ["inspect", str(shard), "--frame", "2", "--ply", str(tmp_path / "c.ply")])
    assert r.exit_code == 0, r.output
    pc = o3d.io.read_point_cloud(str(tmp_path / "c.ply"))
    ls = o3d.io.read_line_set(str(tmp_path / "c_flow.ply"))
    n = len(pc.points)
    assert n > 0 and pc.has_colors() and len(ls.lines) == n and len(ls.points) == 2 * n
