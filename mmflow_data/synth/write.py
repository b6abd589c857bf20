"""Synthesise a whole mmBody root in the real raw layout, with a truth sidecar.

``root/train/sequence_i`` and ``root/test/<scene>/sequence_j``, each with ``calib.txt``,
``radar/frame_K.npy``, ``mesh/frame_K.npz`` and ``truth/frame_K.npz`` (ignored by the raw
reader). The procedural model file lands in ``root/body_model/``. Same seed, same bytes.
"""

from __future__ import annotations

import io
import time
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..arbe import FRAME_RATE_HZ
from ..body_model import load_checked_smplx
from ..errors import UserError
from ..files import OutputError, atomic_write, real, refuse_overlap, remove_output
from .body import build_procedural_body, load_smplx, write_smplx_model
from .motion import make_pose_sequence
from .radar import RadarConfig, RadarSimulator

MODEL_FILE = "body_model/SMPLX_PROCEDURAL.npz"


def procedural_body_model(root: Path | str) -> Path:
    """The procedural body's model file of a synthetic root made without ``--body-model``:
    what ``prepare --body-model`` takes for its triangles and skinning weights."""
    return Path(root) / MODEL_FILE


@dataclass(frozen=True)
class SynthConfig:
    """What to synthesise. Distances in metres from the radar along boresight."""

    train_sequences: int = 4
    test_scenes: tuple[str, ...] = ("lab1",)
    test_sequences: int = 1
    frames: int = 60
    fps: float = FRAME_RATE_HZ
    test_frames: int | None = None  # frames of each test-scene sequence (None: ``frames``)
    seed: int = 0
    distance_m: tuple[float, float] = (2.5, 5.0)
    radar: RadarConfig = field(default_factory=RadarConfig)
    body_model: Path | None = None


#: The nearest a synthetic subject may stand (m): the radar's minimum range, where the
#: body still fits its field of view.
MIN_DISTANCE_M = 0.5


def check_synth_config(cfg: SynthConfig) -> None:
    """UserError naming the option of a degenerate configuration (a root that would hold no
    body returns, or values a radar cannot have)."""
    lo, hi = cfg.distance_m
    if not (np.isfinite(lo) and np.isfinite(hi) and MIN_DISTANCE_M <= lo <= hi):
        raise UserError(f"--distance-m {lo:g} {hi:g}: expected {MIN_DISTANCE_M:g} m <= near <= far (finite)")
    if not (np.isfinite(cfg.fps) and cfg.fps > 0):
        raise UserError(f"--fps {cfg.fps:g}: expected a positive frame rate")
    if not (np.isfinite(cfg.radar.power_noise_db) and cfg.radar.power_noise_db >= 0):
        raise UserError(f"--power-noise-db {cfg.radar.power_noise_db:g}: expected a standard deviation >= 0")
    if not 0 <= cfg.seed < 2**32:
        raise UserError(f"--seed {cfg.seed}: expected 0 <= seed < 2^32")
    for scene in cfg.test_scenes:
        if not isinstance(scene, str) or not scene or "/" in scene or "\\" in scene or scene in (".", ".."):
            raise UserError(f"--test-scenes {scene!r}: a scene is one plain folder name (no '/', '..' or '.')")


#: The zip timestamp of every member: fixed, so that the same seed gives the same bytes.
ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An uncompressed ``.npz`` like ``np.savez`` writes, byte-identical across runs."""
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(arr), allow_pickle=False)
            zf.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=ZIP_EPOCH), buf.getvalue())
    return out.getvalue()


def npy_bytes(arr: np.ndarray) -> bytes:
    """A ``.npy`` file's bytes (no pickles)."""
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arr, allow_pickle=False)
    return buf.getvalue()


def save_npz_deterministic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Like ``np.savez`` but byte-identical across runs (fixed zip timestamps), written atomically."""
    atomic_write(path, npz_bytes(arrays))


#: Seed key of the first test-scene subject. Test subjects are keyed apart from the train
#: subjects, so the held-out people stay the same whatever ``train_sequences`` is, and runs
#: with different amounts of training data are scored on the same subjects.
TEST_SEED_KEY = 1_000_000
#: Seed keys between consecutive test scenes (more test subjects per scene than any use).
TEST_SCENE_STRIDE = 1_000


def sequence_plan(cfg: SynthConfig) -> list[tuple[str, int, int]]:
    """(sequence id, seed key, frames) in generation order; each gets its own subject.
    Train subject i has key i; subject j of the p-th test scene has key
    TEST_SEED_KEY + p * TEST_SCENE_STRIDE + j."""
    plan = [(f"train/sequence_{i}", i, cfg.frames) for i in range(cfg.train_sequences)]
    test_frames = cfg.frames if cfg.test_frames is None else cfg.test_frames
    for p, scene in enumerate(cfg.test_scenes):
        plan += [
            (f"test/{scene}/sequence_{j}", TEST_SEED_KEY + p * TEST_SCENE_STRIDE + j, test_frames)
            for j in range(cfg.test_sequences)
        ]
    return plan


#: The one validation convention of every recipe (the benchmark, the model study and the
#: demo): validation subjects are unseen subjects of their own scene, ``test/lab2/``, and
#: test subjects those of ``test/lab1/``. Learning curves, training lengths and every study
#: choice read the validation scene only, so no choice sees a test subject; lab2 is the
#: one the benchmark, whose results are the most costly to rerun, validated on already.
VAL_SCENE = "lab2"
TEST_SCENE = "lab1"


def validation_splits(cfg: SynthConfig) -> dict[str, str]:
    """``scene_splits`` by the convention above: VAL_SCENE's subjects 'val', those of the
    other test scenes 'test', train subjects 'train'. ``cfg.test_scenes`` must hold
    VAL_SCENE (its place in the tuple only decides which seed keys its subjects get)."""
    if VAL_SCENE not in cfg.test_scenes:
        scenes = ", ".join(cfg.test_scenes) or "(none)"
        raise UserError(f"test scenes {scenes}: the validation scene {VAL_SCENE} is missing")
    return scene_splits(cfg, {VAL_SCENE: "val"})


def scene_splits(cfg: SynthConfig, scene_split: dict[str, str]) -> dict[str, str]:
    """A ``prepare --split`` mapping for the root ``cfg`` makes: train sequences to
    'train', those of test scene S to ``scene_split.get(S, 'test')`` (e.g. a scene of
    validation subjects to 'val')."""
    return {
        seq: "train" if seq.startswith("train/") else scene_split.get(seq.split("/")[1], "test")
        for seq, _, _ in sequence_plan(cfg)
    }


def _calib_line(rng: np.random.Generator) -> str:
    def pose(x):
        a = rng.uniform(-0.05, 0.05, 3)
        c, s = np.cos(a[2]), np.sin(a[2])
        c, s = float(c), float(s)
        R = [[round(c, 6), round(-s, 6), 0.0], [round(s, 6), round(c, 6), 0.0], [0.0, 0.0, 1.0]]
        return {"R": R, "t": [round(float(x), 4), round(float(a[0]), 4), round(float(a[1]), 4)]}

    return repr({"kinect_master": pose(0.1), "kinect_sub": pose(-0.6)}) + "\n"


def _pose_body(model, betas: np.ndarray, seq, transl: np.ndarray, chunk: int = 64):
    """Vertices (T, V, 3) and joints (T, 55, 3) from the real smplx forward pass."""
    # deferred: loads torch (4.3 s to import), which mmflow's other commands do not need
    import torch

    T = len(seq.root_orient)
    verts, joints = [], []
    with torch.no_grad():
        for a in range(0, T, chunk):
            b = min(T, a + chunk)
            n = b - a
            f = lambda x: torch.as_tensor(np.asarray(x[a:b]).reshape(n, -1), dtype=torch.float32)  # noqa: E731
            out = model(
                betas=torch.as_tensor(np.tile(betas, (n, 1)), dtype=torch.float32),
                global_orient=f(seq.root_orient),
                body_pose=f(seq.body_pose),
                left_hand_pose=f(seq.hand_pose[:, 0]),
                right_hand_pose=f(seq.hand_pose[:, 1]),
                transl=f(transl),
                jaw_pose=torch.zeros(n, 3),
                leye_pose=torch.zeros(n, 3),
                reye_pose=torch.zeros(n, 3),
                expression=torch.zeros(n, 10),
                return_verts=True,
            )
            verts.append(out.vertices.numpy().astype(np.float64))
            joints.append(out.joints[:, :55].numpy().astype(np.float64))
    return np.concatenate(verts), np.concatenate(joints)


def synthesize_sequence(seq_dir: Path, index: int, cfg: SynthConfig, model, faces: np.ndarray, on_frame=None) -> int:
    """Write ``cfg.frames`` frames of one sequence; returns frames written. ``index`` (the
    seed key of ``sequence_plan``) seeds the subject and motion."""
    rng = np.random.default_rng([cfg.seed, index])
    betas = np.concatenate([rng.normal(0, 0.8, 5), rng.normal(0, 0.3, 11)])
    x0, y0 = rng.uniform(-0.6, 0.6), rng.uniform(*cfg.distance_m)
    sim = RadarSimulator(cfg.radar, rng, np.array([x0, y0]))
    seq = make_pose_sequence(cfg.frames + 1, cfg.fps, rng, facing_yaw=rng.uniform(-0.3, 0.3))
    v0, j0 = _pose_body(model, betas, seq, np.zeros((cfg.frames + 1, 3)))
    # transl is not the pelvis: place the pelvis at (x0, y0) and the lowest vertex on the floor
    base = np.array([x0 - j0[0, 0, 0], y0 - j0[0, 0, 1], sim.floor_z - v0[0, :, 2].min()])
    transl = base + seq.transl_offset
    verts = v0 + transl[:, None, :]
    joints = j0 + transl[:, None, :]
    for sub in ("radar", "mesh", "truth"):
        (seq_dir / sub).mkdir(parents=True, exist_ok=True)
    (seq_dir / "calib.txt").write_text(_calib_line(rng))
    for k in range(cfg.frames):
        frame_rng = np.random.default_rng([cfg.seed, index, k])
        out = sim.simulate(verts[k], faces, verts[k + 1] - verts[k], cfg.fps, frame_rng)
        atomic_write(seq_dir / "radar" / f"frame_{k}.npy", npy_bytes(out.pop("raw")))
        pose = np.concatenate([transl[k], seq.root_orient[k], seq.body_pose[k].ravel()])
        save_npz_deterministic(
            seq_dir / "mesh" / f"frame_{k}.npz",
            {
                "pose": pose,
                "pose_hand": seq.hand_pose[k].ravel().astype(np.float64),
                "shape": betas,
                "vertices": verts[k],
                "joints": joints[k],
            },
        )
        save_npz_deterministic(seq_dir / "truth" / f"frame_{k}.npz", out)
        if on_frame:
            on_frame()
    return cfg.frames


def synthesize(out_root: Path | str, cfg: SynthConfig, overwrite: bool = False, progress: bool = True) -> dict:
    """Write a synthetic mmBody root. Refuses a non-empty folder unless ``overwrite``, and
    a body model that lies inside the root (replacing the root would delete it)."""

    check_synth_config(cfg)
    model = None
    if cfg.body_model is not None:
        refuse_overlap(real(out_root), [real(cfg.body_model)])
        model = load_checked_smplx(cfg.body_model, load_smplx)  # not an SMPL-X model: refused before any write
    out_root = Path(out_root)
    if out_root.exists() and any(out_root.iterdir()):
        if not overwrite:
            raise OutputError(f"{out_root}: folder is not empty (pass --overwrite to replace it)")
        for sub in ("train", "test", "body_model"):  # a link there is removed, never followed
            remove_output(out_root / sub)
    out_root.mkdir(parents=True, exist_ok=True)
    if model is not None:
        model_path = Path(cfg.body_model)
    else:
        model_path = write_smplx_model(out_root / MODEL_FILE, build_procedural_body())
        model = load_smplx(model_path)
    faces = np.asarray(model.faces, dtype=np.int64)
    plan = sequence_plan(cfg)
    n = sum(frames for _, _, frames in plan)
    start = time.perf_counter()
    with tqdm(total=n, desc="synth", unit="frame", disable=not progress) as bar:
        for sid, key, frames in plan:
            synthesize_sequence(
                out_root / sid, key, replace(cfg, frames=frames), model, faces, on_frame=lambda: bar.update(1)
            )
    seconds = time.perf_counter() - start
    return {
        "root": str(out_root),
        "sequences": len(plan),
        "frames": n,
        "seconds": seconds,
        "frames_per_second": n / max(seconds, 1e-9),
        "body_model": str(model_path),
    }
