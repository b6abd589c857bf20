"""Flow matching for DiFF, as functions: the rectified path and its training draw, the
Doppler-informed start state, the training loss and the Euler sampler. The network itself
is in ``model/network.py``.

Notation (the paper's): S_gt the ground-truth flow (B, N, 3), S_0 the start state,
t ~ U[0, 1] per sample, S_t on the straight path between them, and v_pred the network's
velocity. Flows are metres per frame in the radar frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F

from diff_model.config import TrainConfig

#: A velocity field v(S, t): the flow S (B, N, 3) at time t (a float in [0, 1)) -> dS/dt (B, N, 3).
Velocity = Callable[[torch.Tensor, float], torch.Tensor]


class PathSample(NamedTuple):
    """A point on the probability path between the start S_0 (x_0) and the ground truth
    S_gt (x_1), each (B, N, 3) m per frame, at times t (B,): S_t (x_t, B, N, 3) and the
    velocity target dS_t/dt (B, N, 3) there."""

    s0: torch.Tensor
    s_gt: torch.Tensor
    t: torch.Tensor
    s_t: torch.Tensor
    target: torch.Tensor


def rectified_path(s0: torch.Tensor, s_gt: torch.Tensor, t: torch.Tensor) -> PathSample:
    """The rectified (straight-line) probability path and its velocity target.

    S_t = (1 - t) S_0 + t S_gt and dS_t/dt = S_gt - S_0, constant along the path, so the
    Euler sampler is exact for a perfect v_pred.
    s0, s_gt (B, N, 3); t (B,) -> PathSample(S_0, S_gt, t, S_t (B, N, 3), target (B, N, 3)).
    """
    tt = t[:, None, None]
    return PathSample(s0, s_gt, t, (1 - tt) * s0 + tt * s_gt, s_gt - s0)


@dataclass(frozen=True)
class StartSpec:
    """The numbers of the start state S_0 (``TrainConfig``'s fields of the same meaning):
    the prior ('doppler', 'radial_gt', 'radial_gt_noisy' or 'gaussian'), its scale alpha,
    the noise sigma (m), the Gaussian start's std (m), and the noisy radial prior's
    velocity bin (m per frame), sign-flip probability and per-sample scale std."""

    prior: str
    alpha: float = 1.0
    sigma: float = 0.0
    gaussian_std_m: float = 0.01
    noisy_bin_m: float = 0.0
    noisy_flip_prob: float = 0.0
    noisy_scale_std: float = 0.0

    @classmethod
    def of(cls, cfg: TrainConfig, prior: str | None = None) -> StartSpec:
        """``cfg``'s start state, from ``prior`` (default: the training prior)."""
        return cls(
            prior or cfg.prior,
            cfg.alpha,
            cfg.sigma,
            cfg.gaussian_std_m,
            cfg.noisy_prior_bin_m,
            cfg.noisy_prior_flip_prob,
            cfg.noisy_prior_scale_std,
        )


def noisy_radial_prior(prior_radial: torch.Tensor, xyz: torch.Tensor, spec: StartSpec, generator=None) -> torch.Tensor:
    """The radial projection of the ground truth as a radar would measure it (B, N, 3):
    the radial displacement v = prior . r_hat quantised to the velocity bin
    (``spec.noisy_bin_m`` per frame), its sign flipped for a share ``spec.noisy_flip_prob``
    of points, and scaled per sample by 1 + N(0, noisy_scale_std^2)."""
    r = xyz / xyz.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    v = (prior_radial * r).sum(-1)
    if spec.noisy_bin_m > 0:
        v = torch.round(v / spec.noisy_bin_m) * spec.noisy_bin_m
    flip = torch.rand(v.shape, generator=generator, device=v.device) < spec.noisy_flip_prob
    scale = 1.0 + spec.noisy_scale_std * torch.randn(v.shape[0], 1, generator=generator, device=v.device)
    return (torch.where(flip, -v, v) * scale).unsqueeze(-1) * r


def start_state(spec: StartSpec, prior_doppler, prior_radial, generator=None, noise: bool = True, xyz=None):
    """S_0 = alpha * prior + eps, eps ~ N(0, sigma^2 I); for 'gaussian', S_0 ~ N(0, std^2 I);
    'radial_gt_noisy' needs the points ``xyz`` (B, N, 3) for its line of sight. Priors
    (B, N, 3) in metres per frame."""
    ref = prior_doppler
    if spec.prior == "gaussian":
        return torch.randn(ref.shape, generator=generator, device=ref.device) * spec.gaussian_std_m
    if spec.prior == "radial_gt_noisy":
        base = noisy_radial_prior(prior_radial, xyz, spec, generator)
    else:
        base = prior_doppler if spec.prior == "doppler" else prior_radial
    s0 = spec.alpha * base
    return s0 + start_noise(spec, s0, generator) if noise else s0


def start_noise(spec: StartSpec, like: torch.Tensor, generator=None) -> torch.Tensor | float:
    """eps ~ N(0, sigma^2 I) shaped as ``like`` (B, N, 3), the start state's noise (0
    without it, and for the 'gaussian' prior, which is noise already)."""
    if spec.prior == "gaussian" or spec.sigma <= 0:
        return 0.0
    return spec.sigma * torch.randn(like.shape, generator=generator, device=like.device)


def seeded_generator(device: torch.device, seed: int) -> torch.Generator | None:
    """A random generator on ``device`` seeded with ``seed``; None on the meta device, which
    has none (its tensors hold no values to draw)."""
    if torch.device(device).type == "meta":
        return None
    return torch.Generator(device=device).manual_seed(seed)


class TrainingPass(NamedTuple):
    """What one training pass of DiFF or temporal DiFF returns (their one ``forward``
    contract, ``forward(batch, cfg, generator) -> TrainingPass``): v_pred and its target
    (B, N, 3) m per frame at S_t; with a part-segmentation head and labels (temporal
    DiFF), seg_logits (B, N + M, parts) of frames K and K + 1 and their seg_labels
    (B, N + M), -1 where there is none; with a learned track (``model.track_head``), the
    start before its noise and the ground truth it is trained toward, start and
    start_target (B, N, 3)."""

    velocity: torch.Tensor
    target: torch.Tensor
    seg_logits: torch.Tensor | None = None
    seg_labels: torch.Tensor | None = None
    start: torch.Tensor | None = None
    start_target: torch.Tensor | None = None


def sample_path(s0: torch.Tensor, s_gt: torch.Tensor, generator=None) -> PathSample:
    """The training draw of the path: t ~ U[0, 1] per sample, then ``rectified_path``
    from S_0 (B, N, 3) to S_gt."""
    t = torch.rand(s0.shape[0], generator=generator, device=s0.device)
    return rectified_path(s0, s_gt, t)


class LossTerms(NamedTuple):
    """A training loss and the parts it is made of, for the logs: ``total`` the scalar to
    minimise; ``parts`` its named terms (unweighted), empty where the loss has one term."""

    total: torch.Tensor
    parts: dict[str, torch.Tensor] = {}


def flow_matching_terms(
    out: TrainingPass, valid: torch.Tensor, seg_weight: float = 0.0, track_weight: float = 0.0
) -> LossTerms:
    """The training loss of a pass: MSE(v_pred, dS_t/dt) over the valid points (B, N)
    (``masked_velocity_mse``), plus ``seg_weight`` times the cross-entropy of its part
    logits against their labels, where the pass has them (labels -1 do not count), plus
    ``track_weight`` times the MSE of its learned start against the ground truth, where it
    has one. With either extra term its parts are ``loss_flow`` (the MSE), ``loss_seg``
    (the cross-entropy) and ``loss_track`` (the start's MSE)."""
    flow = masked_velocity_mse(out.velocity, out.target, valid)
    total, parts = flow, {}
    if seg_weight > 0 and out.seg_logits is not None:
        logits = out.seg_logits
        seg = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), out.seg_labels.reshape(-1), ignore_index=-1)
        total, parts["loss_seg"] = total + seg_weight * seg, seg
    if track_weight > 0 and out.start is not None:
        track = masked_velocity_mse(out.start, out.start_target, valid)
        total, parts["loss_track"] = total + track_weight * track, track
    return LossTerms(total, {"loss_flow": flow, **parts} if parts else {})


def flow_matching_loss(
    out: TrainingPass, valid: torch.Tensor, seg_weight: float = 0.0, track_weight: float = 0.0
) -> torch.Tensor:
    """The total of ``flow_matching_terms``."""
    return flow_matching_terms(out, valid, seg_weight, track_weight).total


def masked_velocity_mse(v: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The per-coordinate MSE of v (B, N, 3) against the target over the valid points
    (B, N): sum over valid points of |v - target|^2 / (3 * their number)."""
    err = ((v - target) ** 2).sum(-1)
    mask = valid.float()
    return (err * mask).sum() / mask.sum().clamp(min=1.0) / 3.0


def euler(velocity: Velocity, s0: torch.Tensor, steps: int, unit: float = 1.0, end_time: float = 1.0) -> torch.Tensor:
    """S at ``end_time`` (S_1 by default) from S_0 (B, N, 3) by ``steps`` Euler steps of
    any velocity field given in units of ``unit``: with h = end_time / steps,
    S <- S + unit * h * v(S, i h) for i = 0 .. steps - 1. On the rectified path
    S_tau = (1 - tau) S_0 + tau S_gt, so an end time tau < 1 keeps a share 1 - tau of
    the start: a start better than the field's own end (the centred part track) is
    shrunk toward less."""
    s, h = s0, end_time / steps
    for i in range(steps):
        s = s + velocity(s, i * h) * (unit * h)
    return s
