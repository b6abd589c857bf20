"""Flow matching for DiFF, as functions: the rectified path, the Doppler-informed start
state, the training loss and the Euler sampler. The network itself is in ``network``.

Notation (the paper's): S_gt the ground-truth flow (B, N, 3), S_0 the start state,
t ~ U[0, 1] per sample, S_t on the straight path between them, and v_pred the network's
velocity. Flows are metres per frame in the radar frame.
"""

from __future__ import annotations

import torch

from .config import TrainConfig
from .network import DiFF, Encoded, model_features


def rectified_path(s0: torch.Tensor, s_gt: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The rectified (straight-line) probability path and its velocity target.

    S_t = (1 - t) S_0 + t S_gt and dS_t/dt = S_gt - S_0, constant along the path, so the
    Euler sampler is exact for a perfect v_pred.
    s0, s_gt (B, N, 3); t (B,) -> (S_t (B, N, 3), target (B, N, 3)).
    """
    tt = t[:, None, None]
    return (1 - tt) * s0 + tt * s_gt, s_gt - s0


def noisy_radial_prior(prior_radial: torch.Tensor, xyz: torch.Tensor, cfg: TrainConfig, generator=None) -> torch.Tensor:
    """The radial projection of the ground truth as a radar would measure it (B, N, 3):
    the radial displacement v = prior . r_hat quantised to the velocity bin
    (``noisy_prior_bin_m`` per frame), its sign flipped for a share
    ``noisy_prior_flip_prob`` of points, and scaled per sample by 1 + N(0, scale_std^2)."""
    r = xyz / xyz.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    v = (prior_radial * r).sum(-1)
    if cfg.noisy_prior_bin_m > 0:
        v = torch.round(v / cfg.noisy_prior_bin_m) * cfg.noisy_prior_bin_m
    flip = torch.rand(v.shape, generator=generator, device=v.device) < cfg.noisy_prior_flip_prob
    scale = 1.0 + cfg.noisy_prior_scale_std * torch.randn(v.shape[0], 1, generator=generator, device=v.device)
    return (torch.where(flip, -v, v) * scale).unsqueeze(-1) * r


def start_state(
    prior: str, prior_doppler, prior_radial, cfg: TrainConfig, generator=None, noise: bool = True, xyz=None
):
    """S_0 = alpha * prior + eps, eps ~ N(0, sigma^2 I); for 'gaussian', S_0 ~ N(0, std^2 I);
    'radial_gt_noisy' needs the points ``xyz`` (B, N, 3) for its line of sight."""
    ref = prior_doppler
    if prior == "gaussian":
        return torch.randn(ref.shape, generator=generator, device=ref.device) * cfg.gaussian_std_m
    if prior == "radial_gt_noisy":
        base = noisy_radial_prior(prior_radial, xyz, cfg, generator)
    else:
        base = prior_doppler if prior == "doppler" else prior_radial
    s0 = cfg.alpha * base
    if noise and cfg.sigma > 0:
        s0 = s0 + cfg.sigma * torch.randn(ref.shape, generator=generator, device=ref.device)
    return s0


def flow_matching_loss(net, batch: dict, cfg: TrainConfig, generator=None) -> torch.Tensor:
    """MSE(v_pred(S_t, t, c_t), S_gt - S_0) on a batch of fixed-size clouds (valid points).
    Dynamic conditioning recomputes c from S_t; static uses S_0. ``net`` is a DiFF or its
    DistributedDataParallel wrapper."""
    xyz1, xyz2, gt = batch["pc1"], batch["pc2"], batch["flow"]
    B = xyz1.shape[0]
    s0 = start_state(cfg.prior, batch["prior_doppler"], batch["prior_radial"], cfg, generator, xyz=xyz1)
    t = torch.rand(B, generator=generator, device=xyz1.device)
    st, target = rectified_path(s0, gt, t)
    feats = model_features(batch["feat1"], cfg.model), model_features(batch["feat2"], cfg.model)
    cond = st if cfg.model.conditioning == "dynamic" else s0
    v = net(xyz1, xyz2, *feats, cond, st, t)
    return masked_velocity_mse(v, target, batch["flow_valid"])


def masked_velocity_mse(v: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The per-coordinate MSE of v (B, N, 3) against the target over the valid points
    (B, N): sum over valid points of |v - target|^2 / (3 * their number)."""
    err = ((v - target) ** 2).sum(-1)
    mask = valid.float()
    return (err * mask).sum() / mask.sum().clamp(min=1.0) / 3.0


@torch.no_grad()
def sample_flow(model: DiFF, xyz1, xyz2, feat1, feat2, s0, steps: int = 10) -> torch.Tensor:
    """Euler integration of the learned field from S_0 over t = i/steps; the encoder
    features, c_0 and the decoder's share of c_0 (``Decoder.prepare``) are computed once,
    while S_t and t evolve. s0 (B, N, 3), or (K, N, 3) for K starts of one pair (B = 1)."""
    m = model.cfg
    enc = model.encode(xyz1, xyz2, model_features(feat1, m), model_features(feat2, m))
    if s0.shape[0] != xyz1.shape[0]:  # several starts of one pair: one encoding serves them all
        enc = Encoded(*(t.expand(s0.shape[0], *t.shape[1:]).contiguous() for t in (enc.xyz1, enc.xyz2, enc.f1, enc.f2)))
    return euler_from_condition(model.decoder, model.condition(enc, s0), s0, steps, m.flow_scale_m)


def euler_from_condition(decoder, c: torch.Tensor, s0: torch.Tensor, steps: int, flow_scale_m: float) -> torch.Tensor:
    """S_1 from S_0 (B, N, 3) by ``steps`` Euler steps of the decoder's velocity under the
    fixed condition c (B, N, c_dim): S <- S + v(S, i / steps, c) / steps."""
    cache = decoder.prepare(c)
    B = s0.shape[0]
    t = (torch.arange(steps, device=s0.device, dtype=torch.float32) / steps).repeat_interleave(B)
    time_terms = decoder.time_term(t).view(steps, B, -1)  # every step's in one pass
    s = s0
    for i in range(steps):
        s = s + decoder.step(cache, s / flow_scale_m, time_terms[i]) * (flow_scale_m / steps)
    return s
