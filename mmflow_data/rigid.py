"""Rigid part motions as a person reads them. A part's SE(3) K -> K + 1 is written about
the radar's origin, metres from the body, where a small turn reads as a large translation
(1.6 degrees at 3.3 m is 93 mm). What the part did is its rotation, an angle about an axis,
and the displacement of a point on it, such as the centroid of its returns: under the
rigid flow rule that displacement is the mean flow of those returns.

Shapes: T (4, 4) K -> K + 1 in the radar frame, metres; points (3,) or (N, 3) metres.
"""

from __future__ import annotations

import numpy as np

from . import skeleton as sk

#: Rotation angles below this (radians) have no axis worth naming: the axis is zero.
MIN_AXIS_ANGLE_RAD = 1e-12


def rotation_angle_axis(T: np.ndarray) -> tuple[float, np.ndarray]:
    """The rotation of a (4, 4) or (3, 3) transform: its angle (degrees, in [0, 180]) and
    unit axis (3,) in the radar frame (zeros for no rotation)."""
    aa = sk.rotation_to_axis_angle(np.asarray(T, np.float64)[:3, :3])
    angle = float(np.linalg.norm(aa))
    return float(np.degrees(angle)), aa / angle if angle > MIN_AXIS_ANGLE_RAD else np.zeros(3)


def displacement_at(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """How the transform moves ``points`` (3,) or (N, 3): T p - p, metres, same shape."""
    T, p = np.asarray(T, np.float64), np.asarray(points, np.float64)
    return p @ T[:3, :3].T + T[:3, 3] - p
