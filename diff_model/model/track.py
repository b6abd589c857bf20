"""The part track, as pure tensor functions: over a window of frames, each body part's
centroid (from soft part assignments), its velocity as the weighted least-squares slope
of that centroid over the frame offsets, and the start state it gives a point, the
measured radial Doppler plus the tangential part of the point's part velocity.

Why: the Doppler prior measures only the radial share of the motion. Over one pair a
part's tangential motion is below the radar's cell, but a part centroid fitted over K
frames measures it with an error that falls roughly as K^-1.5.

Shapes: B batch, W frames of the window (offsets o_w, frame K itself at o = 0), N points
per frame, P parts. Positions in metres in the radar frame (radar at the origin),
velocities in metres per frame. The fits run in float32 under autocast too
(``model.precision``): a bf16 centroid at 3.5 m is centimetres off.
"""

from __future__ import annotations

import torch

from diff_model.model.precision import float32_region

#: Part masses (summed soft assignments, in points) below this carry no weight in a
#: fit: a centroid of a fraction of one return says nothing about where the part is.
MIN_PART_MASS = 0.5
#: Denominators below this (frames^2 x points) mean fewer than two distinct offsets
#: carry weight: the slope is undetermined and set to zero.
MIN_SPREAD = 1e-6


def part_centroids(
    xyz: torch.Tensor, weights: torch.Tensor, frame_valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Soft centroids of every part in every frame.

    xyz (B, W, N, 3); weights (B, W, N, P) soft assignments (rows sum to 1; padded or
    repeated points as they come); frame_valid (B, W) bool.
    -> centroids (B, W, P, 3) = sum_i w_ip x_i / sum_i w_ip, and masses (B, W, P) =
    sum_i w_ip, zero in invalid frames and below ``MIN_PART_MASS``.
    """
    mass = weights.sum(dim=2)
    centroids = torch.einsum("bwnp,bwnc->bwpc", weights, xyz) / mass.clamp(min=1e-9).unsqueeze(-1)
    mass = torch.where(mass >= MIN_PART_MASS, mass, torch.zeros_like(mass)) * frame_valid.unsqueeze(-1)
    return centroids, mass


def weighted_slope(offsets: torch.Tensor, values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The slope b of the weighted least-squares line values ~ a + b o over the frames.

    offsets (W,) frames; values (B, W, P, 3); weights (B, W, P) >= 0.
    -> (B, P, 3): b = sum_w u (o - o_bar)(y - y_bar) / sum_w u (o - o_bar)^2 with
    o_bar, y_bar the u-weighted means; zero where fewer than two distinct offsets carry
    weight.
    """
    o = offsets.to(values.dtype).view(1, -1, 1)
    total = weights.sum(dim=1, keepdim=True).clamp(min=1e-9)  # (B, 1, P)
    o_bar = (weights * o).sum(dim=1, keepdim=True) / total  # (B, 1, P)
    y_bar = (weights.unsqueeze(-1) * values).sum(dim=1, keepdim=True) / total.unsqueeze(-1)
    d = o - o_bar  # (B, W, P)
    sxx = (weights * d * d).sum(dim=1)  # (B, P)
    sxy = (weights.unsqueeze(-1) * d.unsqueeze(-1) * (values - y_bar)).sum(dim=1)
    slope = sxy / sxx.clamp(min=MIN_SPREAD).unsqueeze(-1)
    return torch.where((sxx > MIN_SPREAD).unsqueeze(-1), slope, torch.zeros_like(slope))


@float32_region
def part_velocities(
    offsets: torch.Tensor, xyz: torch.Tensor, weights: torch.Tensor, frame_valid: torch.Tensor
) -> torch.Tensor:
    """Each part's velocity (B, P, 3) in m per frame: the slope of its centroid over the
    window, weighted by its mass in each frame. Inputs as ``part_centroids``."""
    centroids, mass = part_centroids(xyz, weights, frame_valid)
    return weighted_slope(offsets, centroids, mass)


@float32_region
def relative_centroids(
    xyz: list[torch.Tensor], weights: list[torch.Tensor], frame_valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each part's centroid in every frame of a window relative to its centroid in the
    first frame, and its masses: xyz[w] (B, N_w, 3), weights[w] (B, N_w, P), frame_valid
    (B, W) -> (B, P, W, 3) m, zero where the part is below ``MIN_PART_MASS`` in either
    frame, and masses (B, P, W) as ``part_centroids`` gives them."""
    per_frame = [
        part_centroids(x.unsqueeze(1), p.unsqueeze(1), frame_valid[:, w : w + 1])
        for w, (x, p) in enumerate(zip(xyz, weights))
    ]
    centroids = torch.cat([c for c, _ in per_frame], dim=1).transpose(1, 2)  # (B, P, W, 3)
    mass = torch.cat([m for _, m in per_frame], dim=1).transpose(1, 2)  # (B, P, W)
    seen = ((mass > 0) & (mass[..., :1] > 0)).unsqueeze(-1)
    return torch.where(seen, centroids - centroids[:, :, :1], torch.zeros_like(centroids)), mass


def part_features(features: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Each part's mean feature in one frame: features (B, N, C), weights (B, N, P) soft
    assignments -> (B, P, C) = sum_i w_ip f_i / sum_i w_ip, zero for a part below
    ``MIN_PART_MASS``."""
    mass = weights.sum(dim=1)
    pooled = torch.einsum("bnp,bnc->bpc", weights, features) / mass.clamp(min=1e-9).unsqueeze(-1)
    return pooled * (mass >= MIN_PART_MASS).unsqueeze(-1).to(pooled.dtype)


def tangential(vectors: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
    """The share of ``vectors`` (B, N, 3) across the line of sight of the points xyz
    (B, N, 3): v - (v . r_hat) r_hat, r_hat = xyz / |xyz| (the radar at the origin)."""
    r = xyz / xyz.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    return vectors - (vectors * r).sum(dim=-1, keepdim=True) * r


def point_velocities(
    xyz: torch.Tensor, weights: torch.Tensor, part_velocity: torch.Tensor, rotation: torch.Tensor | None = None
) -> torch.Tensor:
    """Each point's soft part velocity (B, N, 3) m per frame: sum_p w_ip v_p, and with
    ``rotation`` each part's rigid motion about its centroid c_p in these points,
    sum_p w_ip (v_p + omega_p x (x_i - c_p)).

    xyz (B, N, 3); weights (B, N, P) soft assignments; part_velocity (B, P, 3) m per frame;
    rotation (B, P, 3) rad per frame (small: one frame's rotation as a rate). A part that
    no point carries has no centroid and moves no point.
    """
    velocity = weights @ part_velocity
    if rotation is None:
        return velocity
    every = torch.ones(xyz.shape[0], 1, dtype=torch.bool, device=xyz.device)
    centroids = part_centroids(xyz.unsqueeze(1), weights.unsqueeze(1), every)[0][:, 0]  # (B, P, 3)
    # sum_p w_ip omega_p x (x_i - c_p) = (W omega)_i x x_i - (W (omega x c))_i
    return velocity + torch.cross(weights @ rotation, xyz, dim=-1) - weights @ torch.cross(rotation, centroids, dim=-1)


@float32_region
def track_start(
    radial_prior: torch.Tensor,
    xyz: torch.Tensor,
    weights: torch.Tensor,
    part_velocity: torch.Tensor,
    gain: float,
    rotation: torch.Tensor | None = None,
) -> torch.Tensor:
    """The part-track start state (B, N, 3): the radial prior plus ``gain`` times the
    tangential share of the point's soft part velocity (``point_velocities``).

    radial_prior, xyz (B, N, 3) of frame K; weights (B, N, P) frame K's soft
    assignments; part_velocity (B, P, 3); rotation (B, P, 3) or None (translation only).
    """
    return radial_prior + gain * tangential(point_velocities(xyz, weights, part_velocity, rotation), xyz)


@float32_region
def ragged_part_velocities(
    offsets: torch.Tensor, xyz: list[torch.Tensor], weights: list[torch.Tensor], frame_valid: torch.Tensor
) -> torch.Tensor:
    """``part_velocities`` for frames of different sizes (full clouds at evaluation):
    xyz[w] (B, N_w, 3) and weights[w] (B, N_w, P) per frame, frame_valid (B, W)."""
    per_frame = [
        part_centroids(x.unsqueeze(1), p.unsqueeze(1), frame_valid[:, w : w + 1])
        for w, (x, p) in enumerate(zip(xyz, weights))
    ]
    centroids = torch.cat([c for c, _ in per_frame], dim=1)
    mass = torch.cat([m for _, m in per_frame], dim=1)
    return weighted_slope(offsets, centroids, mass)
