"""Inspection that reads right: the part table's own-motion columns, the animation and
the PLY sequence."""

import shutil
from dataclasses import replace

import h5py
import numpy as np
import open3d as o3d
import pytest
from click.testing import CliRunner
from PIL import Image

from mmflow_data import skeleton as sk
from mmflow_data.cli import main as mm
from mmflow_data.inspection import animate_shard, moved_mm, part_table, view_raw_pair
from mmflow_data.mmbody import MmBodyRoot
from mmflow_data.prepare import PrepareConfig, prepare
from mmflow_data.shards import ALL_FIELDS, PART_FIELDS, ShardFile
from tests.conftest import one_line_error, replace_dataset


def test_part_table_shows_the_parts_own_motion(synth_root):
    view = view_raw_pair(MmBodyRoot(synth_root).sequences[0], 2)
    rows = {r["part"]: r for r in part_table(view)}
    T = view.transforms["kinematic"].transforms
    p = sk.PART_NAMES.index("left_forearm")
    joint = view.joints[sk.PART_JOINT[p]]
    assert rows["left_forearm"]["joint_moved_mm"] == pytest.approx(moved_mm(T[p], joint))
    # each part's own motion is how far its transform moves the centroid of its own mesh vertices
    for q, name in enumerate(sk.PART_NAMES):
        if rows[name]["valid"]:
            assert rows[name]["centroid_moved_mm"] == pytest.approx(moved_mm(T[q], view.part_centroids[q]))
    # its translation about the radar origin is not a motion: far larger than any part's own
    assert max(r["origin_translation_mm"] for r in rows.values() if r["valid"]) > 2 * max(
        r["centroid_moved_mm"] for r in rows.values() if r["valid"]
    )


def test_animation_holds_one_frame_per_pair(shard_dir, tmp_path):

    shard = shard_dir / "train" / "train" / "sequence_0.h5"
    out = animate_shard(shard, tmp_path / "a.gif", "1:4", "top", size_in=(2.0, 2.0), dpi=40)
    im = Image.open(out)
    assert im.n_frames == 3 and im.size == (80, 80)
    r = CliRunner().invoke(mm, ["inspect", str(shard), "--animate", str(tmp_path / "b.gif"), "--frames", "0:2"])
    assert r.exit_code == 0 and Image.open(tmp_path / "b.gif").n_frames == 2
    r = CliRunner().invoke(mm, ["inspect", str(shard), "--animate", str(tmp_path / "c.gif"), "--frames", "50:60"])
    assert r.exit_code == 2 and "no pair with flow" in r.output


def test_ply_sequence(shard_dir, tmp_path):

    shard = shard_dir / "train" / "train" / "sequence_0.h5"
    r = CliRunner().invoke(mm, ["inspect", str(shard), "--ply-sequence", str(tmp_path / "seq"), "--frames", "2:5"])
    assert r.exit_code == 0 and "3 PLY frames" in r.output
    clouds = sorted((tmp_path / "seq").glob("frame_?.ply"))
    assert [c.name for c in clouds] == ["frame_2.ply", "frame_3.ply", "frame_4.ply"]
    assert all(len(o3d.io.read_point_cloud(str(c)).points) > 0 for c in clouds)
    assert np.all([(tmp_path / "seq" / f"frame_{k}_flow.ply").exists() for k in (2, 3, 4)])


def test_inspect_of_a_shard_uses_its_own_config(synth_root, tmp_path):
    out = tmp_path / "out"
    prepare(
        synth_root,
        out,
        PrepareConfig(annotate=replace(PrepareConfig().annotate, solver="kabsch", radius_m=0.3)),
        progress=False,
    )
    shard = out / "train" / "train" / "sequence_0.h5"
    sf = ShardFile(shard)
    n = sf.count(2)
    sf.close()
    r = CliRunner().invoke(mm, ["inspect", str(shard), "--frame", "2"])
    assert r.exit_code == 0 and f"{n} points, solver kabsch" in r.output
    r = CliRunner().invoke(mm, ["inspect", str(shard), "--frame", "2", "--solver", "kinematic"])
    assert "solver kinematic" in r.output  # an explicit option still wins


def test_a_nan_mesh_under_inspect(synth_root, tmp_path):
    seq = tmp_path / "raw" / "train" / "sequence_0"
    shutil.copytree(synth_root / "train" / "sequence_0", seq)
    m = dict(np.load(seq / "mesh" / "frame_3.npz"))
    m["vertices"][0] = np.nan
    np.savez(seq / "mesh" / "frame_3.npz", **m)
    one_line_error(CliRunner().invoke(mm, ["inspect", str(seq), "--frame", "3"]), "frame_3.npz", "NaN")


def test_animation_of_empty_crops(own_shards, tmp_path):
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r+") as f:
        f["frames/offset"][...] = 0  # every frame holds no row
        n = len(f["frames/offset"]) - 1

    for name in (n for n in ALL_FIELDS if n not in PART_FIELDS):  # every per-point dataset
        with h5py.File(shard, "r") as f:
            if name not in f:
                continue
            empty = f[name][:0]
        replace_dataset(shard, name, empty)
    assert n > 0
    one_line_error(
        CliRunner().invoke(mm, ["inspect", str(shard), "--animate", str(tmp_path / "a.gif")]),
        "empty crop",
        "nothing to animate",
    )
