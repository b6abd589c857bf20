"""How far to trust each return's ground-truth flow: a bound on its annotation error and
the margin of its part label. Pure functions on arrays, for the rigid flow rule.

For a return y (the quantised position) labelled with part p, coming from the surface
point x of the true part q with true motion d, the rigid rule's error splits exactly as
(``annotate.error_terms``)

    T_p y - y - d = (T_p - T_q) y  +  (T_q x - x - d)  +  (R_q - I)(y - x)
                     label             skin                offset

and each term is bounded from quantities the annotation already holds:

- offset: |(R - I) e| = 2 sin(theta / 2) |e| for a rotation by theta, and |e| = |y - x|
  is bounded by the radar's cell at y's range (``offset_radius_m``);
- skin: the rigid part against the mesh, measured on the part's own vertices: the
  largest |T_p v_K - v_K+1| over them (``annotate.PartTransforms.max_residual_mm``). On
  the synthetic truth, taking it per distance to the nearest joint instead (4 bins, with
  the neighbouring bins) lowered the median bound by 0.09 mm (2.79 against 2.88 mm) and
  the coverage from 99.7 to 99.5 %, and cost 15 ms per pair (measured on the busy 2-core
  machine, the vertex-to-joint distances most of it): the part's maximum is kept;
- label: where the nearest bone of another part is less than ``LABEL_RISK_MARGIN_M``
  farther than the label's (``label_margin``), the difference of the two parts' motions
  at y; elsewhere the label is taken as right.
"""

from __future__ import annotations

import numpy as np

from . import arbe
from . import skeleton as sk
from .annotate import apply_transforms, bone_distances2, label_margin_of

#: Cells (direction-cosine bins) and range bins by which a return may sit away from the
#: surface point it came from, per axis: half a cell of quantisation plus the radar's
#: point-spread function, which spreads a hit over +-1 range bin and keeps its angle
#: cell. Measured on the synthetic radar with truth (10 subjects, 1400 returns): 99 % of
#: the offsets within 0.83 azimuth and 0.60 elevation cells, all within 1.5 range bins.
OFFSET_ANGLE_CELLS = 1.0
OFFSET_RANGE_BINS = 1.5
#: Below this label margin (m) the return may belong to the other part: 82 % of the wrong
#: labels on the synthetic truth lie below 2 cm (70 % below 1 cm, 96 % below 5 cm), where
#: 2 cm keeps the median bound within 0.3 mm of the bound without a label term.
LABEL_RISK_MARGIN_M = 0.02


def offset_radius_m(points: np.ndarray) -> np.ndarray:
    """The largest offset (N,) m of each return (N, 3) from its surface point: the cell's
    extent at the return's range r, ``OFFSET_ANGLE_CELLS`` x (r du, r dw) across and
    ``OFFSET_RANGE_BINS`` x the range bin along the line of sight, as a radius."""
    r = np.linalg.norm(np.asarray(points, np.float64), axis=1)
    across = OFFSET_ANGLE_CELLS * r
    return np.sqrt(
        (across * arbe.U_STEP) ** 2 + (across * arbe.W_STEP) ** 2 + (OFFSET_RANGE_BINS * arbe.RANGE_STEP_M) ** 2
    )


def rotation_angle(rotations: np.ndarray) -> np.ndarray:
    """Angle (...,) rad of rotation matrices (..., 3, 3), from their trace; NaN stays NaN."""
    cos = (np.trace(rotations, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def label_margin(
    points: np.ndarray, joints: np.ndarray, part: np.ndarray, bones: np.ndarray = sk.BONES
) -> tuple[np.ndarray, np.ndarray]:
    """Margin (N,) m of the part labels ``part`` (N,) of points (N, 3) against the
    skeleton's ``joints`` (J, 3), with the rival part (N,) (``annotate.label_margin_of``;
    the crop computes the same from its own distances)."""
    return label_margin_of(bone_distances2(points, joints, bones), part)


def gt_error_bound(
    points: np.ndarray,
    part: np.ndarray,
    transforms: np.ndarray,
    valid: np.ndarray,
    part_skin_m: np.ndarray,
    margin_m: np.ndarray,
    rival: np.ndarray,
) -> np.ndarray:
    """The bound (N,) m on each return's rigid-rule annotation error: offset + skin +
    label terms (module docstring). ``transforms`` (P, 4, 4) with ``valid`` (P,) and the
    skin term's scale per part ``part_skin_m`` (P,); 0 where the return's own part is
    invalid (its flow is invalid, flow_valid False). The label term is left out where the
    rival part's transform is invalid."""
    part = np.asarray(part, np.int64)
    own_ok = valid[part]
    T = np.where(own_ok[:, None, None], transforms[part], np.eye(4))
    offset = 2.0 * np.sin(rotation_angle(T[:, :3, :3]) / 2.0) * offset_radius_m(points)
    risky = (margin_m < LABEL_RISK_MARGIN_M) & valid[rival] & own_ok
    label = np.zeros(len(points))
    if risky.any():
        y = points[risky]
        label[risky] = np.linalg.norm(
            apply_transforms(T[risky], y) - apply_transforms(transforms[rival[risky]], y), axis=1
        )
    skin = np.nan_to_num(np.asarray(part_skin_m)[part])  # NaN for an invalid part, whose bound is 0 below
    return np.where(own_ok, offset + skin + label, 0.0)
