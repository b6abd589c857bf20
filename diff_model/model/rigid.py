"""Each body part's rigid motion from frame K to K + 1, as pure tensor functions: a twist
(v, omega) per part, fitted by weighted least squares to the measured radial displacements
of the part's returns in frame K, with the part track's velocity as the prior on v and a
ridge on omega; and the flow that twist gives every return.

Why: the annotation moves each part rigidly, and the part track (``model.track``) gives a
part one translation, so a part that turns (a forearm, the head) moves its returns in
directions the track cannot express. The Doppler measures every return's radial share of
its motion, and over a rigid part that share is linear in the part's twist.

Model, first order in the rotation (a limb turns a few hundredths of a radian per frame):
a part with twist (v, omega) about its centroid c moves a point x by
    s(x) = v + omega x (x - c),
whose radial share along r_hat = x / |x| (the radar at the origin) is
    d(x) = r_hat . v + omega . ((x - c) x r_hat).
Since r_hat . (omega x x) = 0, the radial shares see only w = v - omega x c, the part's
motion continued to the radar's origin: its radial component directly, its components
across the line of sight through how the lines of sight fan out over the part (a lever of
centimetres against a range of metres), and nothing of a rotation about the line through
the radar and the centroid. The prior splits w: v is pulled to the part track's velocity u
(weight ``translation_weight`` per unit of mass) and omega to zero (ridge
``rotation_ridge_m2`` per unit of mass), so that a rotation is what the Doppler's w holds
beyond the track's translation, a part without returns keeps the track's translation, and
an infinite ridge gives back the track.

Shapes: B batch, N points, P parts. Positions in metres in the radar frame, displacements
in metres per frame, omega in radians per frame. Solved in float32 under autocast too.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from diff_model.model.precision import float32_region
from diff_model.model.track import MIN_PART_MASS, tangential

#: Returns (summed soft assignments) a part needs for a rotation: omega has three
#: unknowns, and fewer returns than that leave it to the ridge alone; below this the
#: part keeps the track's translation.
MIN_ROTATION_MASS = 4.0


@dataclass(frozen=True)
class TwistPrior:
    """The fit's regularisation, each weight per unit of the part's mass: v is pulled to
    the track's velocity with ``translation_weight`` (dimensionless: 1 counts the prior as
    much as one return's radial measurement, for each of v's three components), omega to
    zero with ``rotation_ridge_m2`` (m^2: a ridge of l^2 weighs omega as a return would on
    a lever arm of l metres)."""

    translation_weight: float = 0.1
    rotation_ridge_m2: float = 1e-3


def radial_rows(xyz: torch.Tensor, centroids: torch.Tensor) -> torch.Tensor:
    """The rows a_i of the linear map from a part's twist to a return's radial
    displacement, d_i = a_i . (v, omega), for every return and part.

    xyz (B, N, 3) m; centroids (B, P, 3) m -> (B, N, P, 6): [r_hat_i, (x_i - c_p) x r_hat_i].
    """
    r = xyz / xyz.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    lever = xyz.unsqueeze(2) - centroids.unsqueeze(1)  # (B, N, P, 3)
    moment = torch.linalg.cross(lever, r.unsqueeze(2).expand_as(lever), dim=-1)
    return torch.cat([r.unsqueeze(2).expand_as(lever), moment], dim=-1)


@float32_region
def part_twists(
    xyz: torch.Tensor,
    radial: torch.Tensor,
    weights: torch.Tensor,
    centroids: torch.Tensor,
    track_velocity: torch.Tensor,
    prior: TwistPrior = TwistPrior(),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each part's twist fitted to its returns' radial displacements.

    xyz (B, N, 3) m of frame K; radial (B, N) m per frame, each return's measured radial
    displacement (the Doppler times the frame interval, signed along r_hat); weights
    (B, N, P) soft assignments; centroids (B, P, 3) m, the parts' centres in frame K;
    track_velocity (B, P, 3) m per frame, the prior on v.
    -> v (B, P, 3) m per frame and omega (B, P, 3) rad per frame minimising
    sum_i w_ip (a_i . (v, omega) - d_i)^2 + m_p (beta |v - u_p|^2 + rho |omega|^2),
    m_p = sum_i w_ip. A part below ``MIN_ROTATION_MASS`` gets (u_p, 0): the track alone.
    """
    a = radial_rows(xyz, centroids)  # (B, N, P, 6)
    mass = weights.sum(dim=1)  # (B, P)
    wa = weights.unsqueeze(-1) * a
    normal = torch.einsum("bnpi,bnpj->bpij", wa, a)
    rhs = torch.einsum("bnpi,bn->bpi", wa, radial)
    diag = torch.tensor(
        [prior.translation_weight] * 3 + [prior.rotation_ridge_m2] * 3, dtype=xyz.dtype, device=xyz.device
    )
    normal = normal + torch.diag_embed(mass.unsqueeze(-1) * diag)
    rhs = rhs + mass.unsqueeze(-1) * torch.cat(
        [prior.translation_weight * track_velocity, torch.zeros_like(track_velocity)], dim=-1
    )
    enough = mass >= max(MIN_ROTATION_MASS, MIN_PART_MASS)
    eye = torch.eye(6, dtype=xyz.dtype, device=xyz.device)
    safe = torch.where(enough[..., None, None], normal, eye)  # a solvable system where the fit is not used
    theta = torch.linalg.solve(safe, rhs.unsqueeze(-1)).squeeze(-1)
    v = torch.where(enough.unsqueeze(-1), theta[..., :3], track_velocity)
    omega = torch.where(enough.unsqueeze(-1), theta[..., 3:], torch.zeros_like(track_velocity))
    return v, omega


def rigid_flow(
    xyz: torch.Tensor, weights: torch.Tensor, centroids: torch.Tensor, v: torch.Tensor, omega: torch.Tensor
) -> torch.Tensor:
    """Each return's motion under its soft parts' twists: s_i = sum_p w_ip (v_p + omega_p x
    (x_i - c_p)).

    xyz (B, N, 3) m; weights (B, N, P); centroids, v, omega (B, P, 3) -> (B, N, 3) m per frame.
    """
    lever = xyz.unsqueeze(2) - centroids.unsqueeze(1)  # (B, N, P, 3)
    per_part = v.unsqueeze(1) + torch.linalg.cross(omega.unsqueeze(1).expand_as(lever), lever, dim=-1)
    return (weights.unsqueeze(-1) * per_part).sum(dim=2)


@float32_region
def twist_start(
    radial_prior: torch.Tensor,
    xyz: torch.Tensor,
    weights: torch.Tensor,
    centroids: torch.Tensor,
    track_velocity: torch.Tensor,
    gain: float,
    prior: TwistPrior = TwistPrior(),
) -> torch.Tensor:
    """The rigid-part start state (B, N, 3): the radial prior plus ``gain`` times the
    tangential share of each return's rigid part motion (``part_twists``, ``rigid_flow``),
    fitted to the prior's own radial displacements. With omega zero it is the part track's
    start (``track.track_start``) up to how v's radial share moves its tangential one.

    radial_prior, xyz (B, N, 3) of frame K; weights (B, N, P); centroids and
    track_velocity (B, P, 3).
    """
    r = xyz / xyz.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    radial = (radial_prior * r).sum(dim=-1)
    v, omega = part_twists(xyz, radial, weights, centroids, track_velocity, prior)
    return radial_prior + gain * tangential(rigid_flow(xyz, weights, centroids, v, omega), xyz)
