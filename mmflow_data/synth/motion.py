"""Pose sequences for synthetic subjects: everyday motions with random amplitude,
phase and tempo, composed onto a relaxed standing posture.

Local joint rotations are axis-angle in the parent frame; at rest every joint frame
is aligned with the model frame (Y up, X subject left, Z subject front). A motion
rotation is applied after the base posture: ``R = R_motion @ R_base``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..skeleton import JOINT_NAMES, rodrigues, rotation_to_axis_angle

MOTIONS = ("walk", "wave", "arm_swing", "squat", "turn", "side_step", "punch")
_J = {n: i for i, n in enumerate(JOINT_NAMES)}
#: Model frame -> radar frame for a subject facing the radar: X->X, Y(up)->Z, Z(front)->-Y.
MODEL_TO_RADAR = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


@dataclass(frozen=True)
class PoseSequence:
    """Per-frame SMPL-X parameters, radar frame. root_orient (T, 3), body_pose (T, 21, 3),
    hand_pose (T, 2, 15, 3), transl_offset (T, 3) in metres (added to the placement)."""

    motions: tuple[str, ...]
    root_orient: np.ndarray
    body_pose: np.ndarray
    hand_pose: np.ndarray
    transl_offset: np.ndarray


def _axis(v: str, angle: np.ndarray) -> np.ndarray:
    e = {"x": (1.0, 0, 0), "y": (0, 1.0, 0), "z": (0, 0, 1.0)}[v]
    return np.asarray(angle)[:, None] * np.asarray(e)


def _base_pose(rng: np.random.Generator) -> np.ndarray:
    """Relaxed standing posture: arms down, elbows slightly bent. (21+1, 3) incl. root slot 0."""
    p = np.zeros((22, 3))
    lower = rng.uniform(1.1, 1.3)
    p[_J["left_shoulder"]] = [0, 0, -lower]
    p[_J["right_shoulder"]] = [0, 0, lower]
    bend = rng.uniform(0.1, 0.3)
    p[_J["left_elbow"]] = [0, -bend, 0]
    p[_J["right_elbow"]] = [0, bend, 0]
    return p


def _motion_offsets(name: str, t_s: np.ndarray, rng: np.random.Generator):
    """Rotation vectors (T, 22, 3), model-frame translation (T, 3) and yaw (T,) of one motion."""
    T = len(t_s)
    rot = np.zeros((T, 22, 3))
    trans = np.zeros((T, 3))
    yaw = np.zeros(T)
    amp = rng.uniform(0.6, 1.0)
    hz = rng.uniform(0.3, 0.8)
    ph = 2 * np.pi * hz * t_s + rng.uniform(0, 2 * np.pi)
    s, c = np.sin(ph), np.cos(ph)
    if name == "walk":
        rot[:, _J["left_hip"]] = _axis("x", -0.45 * amp * s)
        rot[:, _J["right_hip"]] = _axis("x", 0.45 * amp * s)
        rot[:, _J["left_knee"]] = _axis("x", 0.7 * amp * np.clip(s, 0, None))
        rot[:, _J["right_knee"]] = _axis("x", 0.7 * amp * np.clip(-s, 0, None))
        rot[:, _J["left_shoulder"]] = _axis("x", 0.35 * amp * s)
        rot[:, _J["right_shoulder"]] = _axis("x", -0.35 * amp * s)
        trans[:, 1] = 0.02 * amp * np.abs(s)
    elif name == "wave":
        side, sgn = ("right", 1.0) if rng.random() < 0.5 else ("left", -1.0)
        rot[:, _J[f"{side}_shoulder"]] = _axis("z", -sgn * rng.uniform(1.6, 2.0) * np.ones(T))
        rot[:, _J[f"{side}_elbow"]] = _axis("z", -sgn * (0.9 + 0.5 * amp * s))
    elif name == "arm_swing":
        rot[:, _J["left_shoulder"]] = _axis("x", -0.8 * amp * s)
        rot[:, _J["right_shoulder"]] = _axis("x", -0.8 * amp * np.sin(ph + rng.choice([0.0, np.pi])))
    elif name == "squat":
        depth = 0.5 * amp * (1 - c)  # 0..amp
        rot[:, _J["left_hip"]] = _axis("x", -1.2 * depth)
        rot[:, _J["right_hip"]] = _axis("x", -1.2 * depth)
        rot[:, _J["left_knee"]] = _axis("x", 1.9 * depth)
        rot[:, _J["right_knee"]] = _axis("x", 1.9 * depth)
        rot[:, _J["left_ankle"]] = _axis("x", -0.6 * depth)
        rot[:, _J["right_ankle"]] = _axis("x", -0.6 * depth)
        rot[:, _J["spine1"]] = _axis("x", 0.35 * depth)
        rot[:, _J["left_shoulder"]] = _axis("x", -1.2 * depth)
        rot[:, _J["right_shoulder"]] = _axis("x", -1.2 * depth)
        trans[:, 1] = -0.32 * depth
        trans[:, 2] = -0.08 * depth
    elif name == "turn":
        yaw = 0.7 * amp * np.sin(0.5 * ph)
    elif name == "side_step":
        trans[:, 0] = 0.25 * amp * s
        rot[:, _J["left_hip"]] = _axis("z", 0.15 * amp * np.clip(c, 0, None))
        rot[:, _J["right_hip"]] = _axis("z", -0.15 * amp * np.clip(-c, 0, None))
    elif name == "punch":
        for side, sgn, shift in (("left", -1.0, 0.0), ("right", 1.0, np.pi)):
            ext = 0.5 * (1 + np.sin(ph + shift))  # 0 guard .. 1 extended
            rot[:, _J[f"{side}_shoulder"]] = _axis("x", -(0.9 + 0.5 * ext) * amp)
            rot[:, _J[f"{side}_elbow"]] = _axis("y", -sgn * 1.4 * (1 - ext) * amp)
    else:
        raise ValueError(f"unknown motion '{name}' (known: {', '.join(MOTIONS)})")
    return rot, trans, yaw


def make_pose_sequence(
    n_frames: int, fps: float, rng: np.random.Generator, motions: tuple[str, ...] | None = None, facing_yaw: float = 0.0
) -> PoseSequence:
    """Pose parameters for ``n_frames`` frames: two or three random motions (or ``motions``),
    each with a slowly varying envelope, summed,
    a slight sway on the spine, and the model-to-radar turn in the root rotation."""
    t_s = np.arange(n_frames) / fps
    if motions is None:
        motions = tuple(rng.choice(MOTIONS, size=int(rng.integers(2, 4)), replace=False))
    base = _base_pose(rng)
    rot = np.zeros((n_frames, 22, 3))
    trans = np.zeros((n_frames, 3))
    yaw = np.full(n_frames, facing_yaw)
    for m in motions:
        r, tr, y = _motion_offsets(m, t_s, rng)
        # a slowly varying envelope: the motion fades in and out over the sequence
        env = 0.6 + 0.4 * np.sin(2 * np.pi * rng.uniform(0.05, 0.2) * t_s + rng.uniform(0, 2 * np.pi))
        rot += r * env[:, None, None]
        trans += tr * env[:, None]
        yaw += y * env
    sway = rng.uniform(0.01, 0.04)
    ph = rng.uniform(0, 2 * np.pi)
    rot[:, _J["spine2"]] += _axis("z", sway * np.sin(2 * np.pi * 0.3 * t_s + ph))
    R_local = rodrigues(rot) @ rodrigues(base)[None]
    body = rotation_to_axis_angle(R_local[:, 1:22])
    cy, sy = np.cos(yaw), np.sin(yaw)
    Rz = np.zeros((n_frames, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = cy, -sy, sy, cy, 1.0
    R_root = Rz @ MODEL_TO_RADAR @ rodrigues(rot[:, 0])
    root = rotation_to_axis_angle(R_root)
    # translation offsets are in the subject's model frame, turned into the radar frame
    transl = np.einsum("tij,tj->ti", Rz @ MODEL_TO_RADAR, trans)
    return PoseSequence(tuple(str(m) for m in motions), root, body, np.zeros((n_frames, 2, 15, 3)), transl)
