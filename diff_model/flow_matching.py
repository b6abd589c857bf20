"""Cost volume, decoder, the DiFF network, the rectified-flow path, the loss and the
Euler sampler. Flows are metres per frame in the radar frame."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn

from .config import ModelConfig, TrainConfig
from .encoder import Encoder, _kan, neighbour_kan_max
from .neighbors import knn


class CostVolume(nn.Module):
    """Warp the source by S, gather k target neighbours, KAN aggregator on [source feature,
    neighbour feature, neighbour xyz - warped xyz], max-pool (no norm, no ReLU after).
    -> (B, N, cost_width)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.k = cfg.k_cost
        self.aggregate = _kan(cfg, 2 * cfg.width + 3, cfg.cost_width)

    def forward(self, xyz1, f1, xyz2, f2, flow):
        warped = xyz1 + flow
        idx = knn(warped, xyz2, self.k)
        return neighbour_kan_max(self.aggregate, f1, warped, f2, xyz2, idx)


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """t (B,) in [0, 1] -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    ang = t.float()[:, None] * 1000.0 * freqs[None]
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)


class Decoder(nn.Module):
    """Time embedding and the current flow, each projected by a small MLP to the width of
    c, summed with c; a two-layer KAN decoder and a linear head regress the velocity."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c_dim = cfg.cost_width + cfg.width
        self.time_dim = cfg.time_dim
        self.time_mlp = nn.Sequential(nn.Linear(cfg.time_dim, c_dim), nn.SiLU(), nn.Linear(c_dim, c_dim))
        self.flow_mlp = nn.Sequential(nn.Linear(3, c_dim), nn.SiLU(), nn.Linear(c_dim, c_dim))
        self.layers = nn.Sequential(_kan(cfg, c_dim, cfg.cost_width), _kan(cfg, cfg.cost_width, cfg.width))
        self.head = nn.Linear(cfg.width, 3)
        # zero-initialised output: an untrained model leaves the start state where it is,
        # so DiFF begins exactly at its Doppler-informed prior and learns corrections to it
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, c, flow_scaled, t):
        h = c + self.flow_mlp(flow_scaled) + self.time_mlp(sinusoidal_embedding(t, self.time_dim)).unsqueeze(1)
        return self.head(self.layers(h))

    def prepare(self, c) -> "DecoderCache":
        """What stays fixed while only S_t and t change (the Euler sampler). The first KAN
        layer is linear before its LayerNorm, so W1 (c + L2 z + tau) + b1 splits into
        W1 c + b1 + W1 b2 (kept), (W1 L2) z (one folded matrix) and W1 tau (one row)."""
        first = self.layers[0].linear
        last = self.flow_mlp[2]
        return DecoderCache(base=first(c) + first.weight @ last.bias, flow_weight=first.weight @ last.weight)

    def time_term(self, t):
        """W1 tau(t) (B, cost_width): the time embedding's share of the first layer."""
        return self.time_mlp(sinusoidal_embedding(t, self.time_dim)) @ self.layers[0].linear.weight.T

    def step(self, cache: "DecoderCache", flow_scaled, time_term):
        """forward(c, flow_scaled, t) from ``prepare(c)`` and ``time_term(t)``, equal up to
        rounding."""
        first, second = self.layers
        z = self.flow_mlp[1](self.flow_mlp[0](flow_scaled))
        h = first.activate(nn.functional.linear(z, cache.flow_weight) + (cache.base + time_term.unsqueeze(1)))
        return self.head(second(h))


@dataclass
class DecoderCache:
    """base (B, N, cost_width): W1 c + b1 + W1 b2; flow_weight (cost_width, c_dim): W1 L2."""

    base: torch.Tensor
    flow_weight: torch.Tensor


@dataclass
class Encoded:
    """Cached per-pair quantities. xyz1 (B, N, 3), xyz2 (B, M, 3), f1 (B, N, C), f2 (B, M, C)."""

    xyz1: torch.Tensor
    xyz2: torch.Tensor
    f1: torch.Tensor
    f2: torch.Tensor


class DiFF(nn.Module):
    """v_pred(S_t, t, c) for a pair of clouds of any sizes (PC1 N points, PC2 M points)."""

    def __init__(self, cfg: ModelConfig, n_features: int = 2):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg, n_features)
        self.cost = CostVolume(cfg)
        self.decoder = Decoder(cfg)

    def encode(self, xyz1, xyz2, feat1=None, feat2=None) -> Encoded:
        """Both clouds through the shared encoder, centred on PC1's mean. Clouds of equal
        size go through as one batch of 2B (the encoder is per cloud, so this is exact)."""
        centre = xyz1.mean(dim=1, keepdim=True)
        if xyz1.shape == xyz2.shape and (feat1 is None) == (feat2 is None) and (
                feat1 is None or feat1.shape == feat2.shape):
            both = self.encoder(torch.cat([xyz1, xyz2]), None if feat1 is None else torch.cat([feat1, feat2]),
                                torch.cat([centre, centre]))
            f1, f2 = both.chunk(2)
            return Encoded(xyz1, xyz2, f1, f2)
        return Encoded(xyz1, xyz2, self.encoder(xyz1, feat1, centre), self.encoder(xyz2, feat2, centre))

    def condition(self, enc: Encoded, flow: torch.Tensor) -> torch.Tensor:
        """c = [cost volume at the source warped by ``flow``, source features]."""
        return torch.cat([self.cost(enc.xyz1, enc.f1, enc.xyz2, enc.f2, flow), enc.f1], dim=-1)

    def velocity(self, c, flow, t):
        s = self.cfg.flow_scale_m
        return self.decoder(c, flow / s, t) * s

    def forward(self, xyz1, xyz2, feat1, feat2, cond_flow, flow_t, t):
        """One full pass: v_pred(S_t, t, c(cond_flow)). feat* are normalised features or None."""
        enc = self.encode(xyz1, xyz2, feat1, feat2)
        return self.velocity(self.condition(enc, cond_flow), flow_t, t)


def normalise_features(feat: torch.Tensor, cfg: ModelConfig) -> torch.Tensor:
    """[velocity m/s, power dB (or intensity)] -> roughly unit scale."""
    return torch.stack([feat[..., 0] / 2.0, (feat[..., 1] - cfg.power_offset) / cfg.power_scale], dim=-1)


def start_state(prior: str, prior_doppler, prior_radial, cfg: TrainConfig, generator=None, noise: bool = True):
    """S_0 = alpha * prior + eps, eps ~ N(0, sigma^2 I); for 'gaussian', S_0 ~ N(0, std^2 I)."""
    ref = prior_doppler
    if prior == "gaussian":
        return torch.randn(ref.shape, generator=generator, device=ref.device) * cfg.gaussian_std_m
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
    s0 = start_state(cfg.prior, batch["prior_doppler"], batch["prior_radial"], cfg, generator)
    t = torch.rand(B, generator=generator, device=xyz1.device)
    st = (1 - t)[:, None, None] * s0 + t[:, None, None] * gt
    feats = ((normalise_features(batch["feat1"], cfg.model), normalise_features(batch["feat2"], cfg.model))
             if cfg.model.use_features else (None, None))
    cond = st if cfg.model.conditioning == "dynamic" else s0
    v = net(xyz1, xyz2, *feats, cond, st, t)
    err = ((v - (gt - s0)) ** 2).sum(-1)
    mask = batch["flow_valid"].float()
    return (err * mask).sum() / mask.sum().clamp(min=1.0) / 3.0


@torch.no_grad()
def sample_flow(model: DiFF, xyz1, xyz2, feat1, feat2, s0, steps: int = 10) -> torch.Tensor:
    """Euler integration of the learned field from S_0 over t = i/steps; the encoder
    features, c_0 and the decoder's share of c_0 (``Decoder.prepare``) are computed once,
    while S_t and t evolve."""
    m = model.cfg
    f1, f2 = (normalise_features(feat1, m), normalise_features(feat2, m)) if m.use_features else (None, None)
    enc = model.encode(xyz1, xyz2, f1, f2)
    cache = model.decoder.prepare(model.condition(enc, s0))
    B = xyz1.shape[0]
    t = (torch.arange(steps, device=xyz1.device, dtype=torch.float32) / steps).repeat_interleave(B)
    time_terms = model.decoder.time_term(t).view(steps, B, -1)  # every step's in one pass
    scale = m.flow_scale_m
    s = s0
    for i in range(steps):
        s = s + model.decoder.step(cache, s / scale, time_terms[i]) * (scale / steps)
    return s
