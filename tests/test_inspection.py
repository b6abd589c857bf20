"""Inspection that reads right: the part table's own-motion columns, the animation and
the PLY sequence."""

import numpy as np
import open3d as o3d
import pytest
from click.testing import CliRunner
from PIL import Image

from mmflow_data import skeleton as sk
from mmflow_data.cli import main as mm
from mmflow_data.inspection import animate_shard, moved_mm, part_table, view_raw_pair
from mmflow_data.mmbody import MmBodyRoot


def test_part_table_shows_the_parts_own_motion(synth_root):
    view = view_raw_pair(MmBodyRoot(synth_root).sequences[0], 2)
    rows = {r["part"]: r for r in part_table(view)}
    T = view.transforms["kinematic"].transforms
    p = sk.PART_NAMES.index("left_forearm")
    joint = view.joints[sk.PART_JOINT[p]]
    assert rows["left_forearm"]["joint_moved_mm"] == pytest.approx(moved_mm(T[p], joint))
    # the part's own motion is centimetres; its translation about the radar origin is not a motion
    for r in rows.values():
        if r["valid"]:
            assert r["centroid_moved_mm"] < 100.0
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
