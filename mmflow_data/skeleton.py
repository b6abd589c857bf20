"""The SMPL-X kinematic tree, its bones and body parts, and forward kinematics.

Everything here is data tables plus pure numpy functions. Frames: SMPL-X pose
parameters are axis-angle rotations, local to each joint's parent; chaining them
along the tree gives each joint's global rotation in the radar frame (the root
rotation of mmBody already carries the model's Y-up to the radar's Z-up turn).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

JOINT_NAMES: tuple[str, ...] = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "jaw",
    "left_eye",
    "right_eye",
    "left_index1",
    "left_index2",
    "left_index3",
    "left_middle1",
    "left_middle2",
    "left_middle3",
    "left_pinky1",
    "left_pinky2",
    "left_pinky3",
    "left_ring1",
    "left_ring2",
    "left_ring3",
    "left_thumb1",
    "left_thumb2",
    "left_thumb3",
    "right_index1",
    "right_index2",
    "right_index3",
    "right_middle1",
    "right_middle2",
    "right_middle3",
    "right_pinky1",
    "right_pinky2",
    "right_pinky3",
    "right_ring1",
    "right_ring2",
    "right_ring3",
    "right_thumb1",
    "right_thumb2",
    "right_thumb3",
)
NUM_JOINTS = 55

PARENTS: np.ndarray = np.array(
    [
        -1,
        0,
        0,
        0,
        1,
        2,
        3,
        4,
        5,
        6,
        7,
        8,
        9,
        9,
        9,
        12,
        13,
        14,
        16,
        17,
        18,
        19,
        15,
        15,
        15,
        20,
        25,
        26,
        20,
        28,
        29,
        20,
        31,
        32,
        20,
        34,
        35,
        20,
        37,
        38,
        21,
        40,
        41,
        21,
        43,
        44,
        21,
        46,
        47,
        21,
        49,
        50,
        21,
        52,
        53,
    ],
    dtype=np.int64,
)

#: Bone segments (parent, child), one per non-root joint, ordered by child index.
BONES: np.ndarray = np.stack([PARENTS[1:], np.arange(1, NUM_JOINTS)], axis=1)
NUM_BONES = len(BONES)
#: The 21 body bones (children 1..21), without jaw, eyes and fingers.
BODY_BONE_MASK: np.ndarray = BONES[:, 1] <= 21

# ---------------------------------------------------------------------------
# Body parts. A part is a joint that owns bones (its child bones); finger bones
# merge into the wrist part and jaw/eye bones into the head part. The table is
# (part name, driving joint, coarse class).
# ---------------------------------------------------------------------------
COARSE_NAMES: tuple[str, ...] = ("head", "torso", "left_arm", "right_arm", "left_leg", "right_leg")

PART_TABLE: tuple[tuple[str, str, str], ...] = (
    ("pelvis", "pelvis", "torso"),
    ("left_thigh", "left_hip", "left_leg"),
    ("right_thigh", "right_hip", "right_leg"),
    ("spine1", "spine1", "torso"),
    ("left_shin", "left_knee", "left_leg"),
    ("right_shin", "right_knee", "right_leg"),
    ("spine2", "spine2", "torso"),
    ("left_foot", "left_ankle", "left_leg"),
    ("right_foot", "right_ankle", "right_leg"),
    ("spine3", "spine3", "torso"),
    ("neck", "neck", "head"),
    ("left_collar", "left_collar", "torso"),
    ("right_collar", "right_collar", "torso"),
    ("head", "head", "head"),
    ("left_upper_arm", "left_shoulder", "left_arm"),
    ("right_upper_arm", "right_shoulder", "right_arm"),
    ("left_forearm", "left_elbow", "left_arm"),
    ("right_forearm", "right_elbow", "right_arm"),
    ("left_hand", "left_wrist", "left_arm"),
    ("right_hand", "right_wrist", "right_arm"),
)
PART_NAMES: tuple[str, ...] = tuple(p[0] for p in PART_TABLE)
NUM_PARTS = len(PART_TABLE)
#: Joint index driving each part, (P,).
PART_JOINT: np.ndarray = np.array([JOINT_NAMES.index(p[1]) for p in PART_TABLE], dtype=np.int64)
#: Coarse class index of each part, (P,).
PART_COARSE: np.ndarray = np.array([COARSE_NAMES.index(p[2]) for p in PART_TABLE], dtype=np.uint8)


def _joint_part() -> np.ndarray:
    """Part index of every joint, (NUM_JOINTS,): the part it drives, else that of its
    nearest driving ancestor (finger joints -> wrist; jaw and eyes -> head)."""
    joint_to_part = {int(j): i for i, j in enumerate(PART_JOINT)}
    out = np.empty(NUM_JOINTS, dtype=np.int64)
    for j in range(NUM_JOINTS):
        q = j
        while q not in joint_to_part:
            q = int(PARENTS[q])
        out[j] = joint_to_part[q]
    return out


#: Part index of every joint, (NUM_JOINTS,).
JOINT_PART: np.ndarray = _joint_part()
#: Part index owning each bone, (NUM_BONES,): that of its parent joint.
BONE_PART: np.ndarray = JOINT_PART[BONES[:, 0]]
#: Part index of each part's parent in the kinematic tree (the part of its driving joint's
#: parent joint), (P,); -1 for the pelvis, the root.
PART_PARENT: np.ndarray = np.array([-1 if j == 0 else JOINT_PART[PARENTS[j]] for j in PART_JOINT], dtype=np.int64)


def rodrigues(axis_angle: np.ndarray) -> np.ndarray:
    """Rotation matrices from axis-angle vectors: (..., 3) -> (..., 3, 3) (scipy's
    ``Rotation``; measured 3x faster than the hand-written Rodrigues formula on 55 joints)."""
    aa = np.asarray(axis_angle, dtype=np.float64)
    return Rotation.from_rotvec(aa.reshape(-1, 3)).as_matrix().reshape(aa.shape[:-1] + (3, 3))


def rotation_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """Axis-angle vectors from rotation matrices: (..., 3, 3) -> (..., 3), angle in
    [0, pi] (scipy's ``Rotation``, exact up to rounding also as the angle nears pi)."""
    R = np.asarray(R, dtype=np.float64)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def full_pose(root_orient: np.ndarray, body_pose: np.ndarray, hand_pose: np.ndarray | None = None) -> np.ndarray:
    """Local axis-angle of all 55 joints, (55, 3).

    root_orient (3,), body_pose (21, 3), hand_pose (2, 15, 3) left then right or None;
    jaw and eyes are zero, as mmBody stores none.
    """
    pose = np.zeros((NUM_JOINTS, 3))
    pose[0] = root_orient
    pose[1:22] = np.asarray(body_pose).reshape(21, 3)
    if hand_pose is not None:
        hp = np.asarray(hand_pose).reshape(2, 15, 3)
        pose[25:40] = hp[0]
        pose[40:55] = hp[1]
    return pose


def global_rotations(local_pose: np.ndarray) -> np.ndarray:
    """Chain local rotations along the tree: (55, 3) axis-angle -> (55, 3, 3) global."""
    local = rodrigues(np.asarray(local_pose).reshape(NUM_JOINTS, 3))
    out = np.empty_like(local)
    out[0] = local[0]
    for j in range(1, NUM_JOINTS):  # parents always precede children
        out[j] = out[PARENTS[j]] @ local[j]
    return out


def part_rigid_motions(rot_a: np.ndarray, joints_a: np.ndarray, rot_b: np.ndarray, joints_b: np.ndarray) -> np.ndarray:
    """Rigid motion of every part from frame a to frame b, (P, 4, 4).

    For the part driven by joint j: R = R_j(b) R_j(a)^T and t = J_j(b) - R J_j(a).
    rot_* are (55, 3, 3) global rotations, joints_* (55, 3) joint positions in metres.
    """
    j = PART_JOINT
    R = rot_b[j] @ np.swapaxes(rot_a[j], -1, -2)
    t = joints_b[j] - np.einsum("pij,pj->pi", R, joints_a[j])
    T = np.zeros((NUM_PARTS, 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T


def mirror_permutation(part_names) -> np.ndarray:
    """Part index -> the index of its mirror image (left_* <-> right_*; a part without a
    side maps to itself), for labels under a left-right mirror."""
    names = [str(n) for n in part_names]
    swap = {"left_": "right_", "right_": "left_"}
    out = np.arange(len(names))
    for i, n in enumerate(names):
        side = next((a for a in swap if n.startswith(a)), None)
        if side and swap[side] + n[len(side) :] in names:
            out[i] = names.index(swap[side] + n[len(side) :])
    return out
