import io
import json

import numpy as np
import pytest
from click.testing import CliRunner

from mmflow_data.cli import main
from mmflow_data.mmbody import MmBodyError, MmBodyRoot, decode_rgb, encode_rgb, parse_npy, read_mesh, read_radar
from mmflow_data.prepare import PrepareConfig, prepare
from tests.conftest import copy_sequence, one_line_error, write_frame


@pytest.fixture
def root(tmp_path):
    r = tmp_path / "raw"
    s0 = r / "train" / "sequence_0"
    for k in (0, 1, 2, 3, 5, 6, 10):  # gaps 4 and 7..9
        write_frame(s0, k, n_points=40 + k)
    s2 = r / "train" / "sequence_2"
    for k in range(3):
        write_frame(s2, k)
    t = r / "test" / "lab1" / "sequence_0"
    for k in range(4):
        write_frame(t, k, n_points=30)
    bad = np.zeros((10475, 3))
    bad[3] = np.nan
    write_frame(t, 2, n_points=30, vertices=bad)  # NaN mesh: frame 2 invalid
    return r


def test_sequence_ids_frames_gaps_pairs(root):
    mb = MmBodyRoot(root)
    assert [s.seq_id for s in mb] == ["train/sequence_0", "train/sequence_2", "test/lab1/sequence_0"]
    s0 = mb.sequence("train/sequence_0")
    assert s0.frames == [0, 1, 2, 3, 5, 6, 10]
    assert s0.gaps == [(4, 4), (7, 9)]
    assert s0.pairs() == [(0, 1), (1, 2), (2, 3), (5, 6)]
    t = mb.sequence("test/lab1/sequence_0")
    assert t.invalid_frames() == [2]
    assert t.pairs() == [(0, 1)]


def test_numeric_not_lexical_sort(tmp_path):
    s = tmp_path / "train" / "sequence_0"
    for k in (2, 10, 1):
        write_frame(s, k)
    assert MmBodyRoot(tmp_path).sequences[0].frames == [1, 2, 10]


def test_radar_fields_denormals_and_negative_zero(tmp_path):
    p = tmp_path / "frame_0.npy"
    rgb = np.array([[1, 2, 3], [255, 128, 0], [0, 0, 1]], np.uint8)
    raw = np.zeros((3, 6))
    raw[:, :3] = [[1, 2, 3], [4, 5, 6], [7, 8, 9]]
    raw[:, 3] = encode_rgb(rgb)
    raw[:, 4] = [-0.0, 0.5, -0.25]
    raw[:, 5] = [88.0, 100.0625, 140.5]
    np.save(p, raw)
    f = read_radar(p)
    assert np.array_equal(f.rgb, rgb) and np.array_equal(decode_rgb(raw[:, 3]), rgb)
    assert 0 < raw[2, 3] < 1.2e-38  # a denormal float, read as it is
    assert np.signbit(f.velocity[0]) and f.velocity[0] == 0.0
    assert f.xyz.shape == (3, 3) and f.power[1] == 100.0625


@pytest.mark.parametrize(
    "case,needle",
    [
        ("missing", "missing"),
        ("garbage", "not a valid .npy"),
        ("shape", "shape (N, 6)"),
        ("dtype", "float64"),
        ("truncated", "not a valid .npy"),
    ],
)
def test_bad_radar_names_file(tmp_path, case, needle):
    p = tmp_path / "radar" / "frame_0.npy"
    p.parent.mkdir()
    if case == "garbage":
        p.write_bytes(b"hello, not numpy")
    elif case == "shape":
        np.save(p, np.zeros((5, 4)))
    elif case == "dtype":
        np.save(p, np.zeros((5, 6), np.float32))
    elif case == "truncated":
        np.save(p, np.zeros((500, 6)))
        p.write_bytes(p.read_bytes()[:1000])
    with pytest.raises(MmBodyError) as e:
        read_radar(p)
    assert str(p) in str(e.value) and needle in str(e.value)


@pytest.mark.parametrize(
    "case,needle",
    [
        ("key", "lacks key 'joints'"),
        ("shape", "'vertices' has shape"),
        ("truncated", "not a valid .npz"),
        ("dtype", "dtype"),
    ],
)
def test_bad_mesh_names_file(tmp_path, case, needle):
    p = tmp_path / "frame_0.npz"
    good = dict(
        pose=np.zeros(69),
        pose_hand=np.zeros(90),
        shape=np.zeros(16),
        vertices=np.zeros((10475, 3)),
        joints=np.zeros((55, 3)),
    )
    if case == "key":
        good.pop("joints")
    elif case == "shape":
        good["vertices"] = np.zeros((100, 3))
    elif case == "dtype":
        good["shape"] = np.zeros(16, np.int64)
    np.savez(p, **good)
    if case == "truncated":
        p.write_bytes(p.read_bytes()[:5000])
    with pytest.raises(MmBodyError) as e:
        read_mesh(p)
    assert str(p) in str(e.value) and needle in str(e.value)


def test_missing_root_and_not_a_root(tmp_path):
    with pytest.raises(MmBodyError, match="does not exist"):
        MmBodyRoot(tmp_path / "nope")
    with pytest.raises(MmBodyError, match="neither a 'train/' nor a 'test/'"):
        MmBodyRoot(tmp_path)


def test_calib_is_parsed_without_eval(tmp_path):
    s = tmp_path / "train" / "sequence_0"
    write_frame(s, 0)
    assert MmBodyRoot(tmp_path).sequences[0].calib()["kinect_master"]["t"] == [0, 0, 0]
    (s / "calib.txt").write_text("__import__('os').system('echo pwned')\n")
    with pytest.raises(MmBodyError, match="calib.txt"):
        MmBodyRoot(tmp_path).sequences[0].calib()


def test_validate_cli_counts(root):
    r = CliRunner().invoke(main, ["validate", str(root), "--json"])
    assert r.exit_code == 0, r.output
    rep = {s["sequence"]: s for s in json.loads(r.output)["sequences"]}
    s0 = rep["train/sequence_0"]
    assert s0["frames"] == 7 and s0["pairs"] == 4 and s0["gaps"] == [[4, 4], [7, 9]]
    assert s0["radar_points"] == {"min": 40, "median": 43.0, "max": 50}
    assert rep["test/lab1/sequence_0"]["invalid_frames"] == [2]
    text = CliRunner().invoke(main, ["validate", str(root)])
    assert "train/sequence_2" in text.output and "valid pairs" in text.output


def test_validate_cli_fails_on_non_root(tmp_path):
    r = CliRunner().invoke(main, ["validate", str(tmp_path)])
    assert r.exit_code != 0 and "not an mmBody root" in r.output


def test_parse_npy_equals_np_load(tmp_path):
    """The direct .npy parser against np.load: dtypes, shapes (0-d, empty, 3-d), a
    Fortran-order array (handed to np.load), writable results, truncation refused."""

    rng = np.random.default_rng(0)
    arrays = [
        rng.normal(size=(7, 6)),
        rng.normal(size=5).astype(np.float32),
        np.arange(12, dtype=">i4").reshape(2, 3, 2),
        np.array(3.5),
        np.zeros((0, 3)),
        np.asfortranarray(rng.normal(size=(4, 3))),
        np.array([True, False]),
    ]
    for a in arrays:
        buf = io.BytesIO()
        np.save(buf, a)
        got = parse_npy(buf.getvalue())
        assert got.dtype == a.dtype and got.shape == a.shape and np.array_equal(got, a)
        if got.size:
            got.flat[0] = got.flat[0]  # writable
    buf = io.BytesIO()
    np.save(buf, arrays[0])
    with pytest.raises(ValueError, match="truncated"):
        parse_npy(buf.getvalue()[:-8])


def test_zero_padded_frame_names_are_read(synth_root, tmp_path):
    seq = copy_sequence(synth_root, tmp_path / "raw")
    for sub, ext in (("radar", "npy"), ("mesh", "npz")):
        for p in (seq / sub).glob(f"frame_*.{ext}"):
            p.rename(p.with_name(f"frame_{int(p.stem[6:]):04d}.{ext}"))
    r = CliRunner().invoke(main, ["validate", str(tmp_path / "raw"), "--json"])
    rep = json.loads(r.output)["sequences"][0]
    assert rep["frames"] == 8 and rep["pairs"] == 7 and not rep["errors"]
    s = prepare(tmp_path / "raw", tmp_path / "o", PrepareConfig(), progress=False)
    assert s["pairs_written"] == 7


def test_a_radar_frame_linked_to_itself(synth_root, tmp_path):
    """A link loop: prepare skips the frame and counts it, inspect and validate name it."""
    raw = tmp_path / "raw"
    copy_sequence(synth_root, raw)
    frame = raw / "train" / "sequence_0" / "radar" / "frame_3.npy"
    frame.unlink()
    frame.symlink_to(frame)
    s = prepare(raw, tmp_path / "o", PrepareConfig(), progress=False)["sequences"][0]
    assert list(s["skipped"]) == ["3"] and "frame_3.npy" in s["skipped"]["3"], s
    one_line_error(CliRunner().invoke(main, ["inspect", str(frame.parents[1]), "--frame", "3"]), "frame_3.npy")
    report = CliRunner().invoke(main, ["validate", str(raw)])  # a report: the bad frame is one of its rows
    assert report.exit_code == 0 and "frame_3.npy: cannot read (Too many levels of symbolic links)" in report.output
