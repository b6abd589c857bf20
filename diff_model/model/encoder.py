"""The KAN-attention geometric encoder, shared by PC1 and PC2. Full resolution: the
output has one feature per input point."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from diff_model.config import ModelConfig
from diff_model.model.kan import KANLayer
from diff_model.model.neighbors import knn
from diff_model.model.precision import float32_region


def kan_layer(cfg: ModelConfig, i: int, o: int) -> KANLayer:
    """A KAN (or, with activation 'mlp', linear + LayerNorm + SiLU) layer i -> o of the config."""
    return KANLayer(i, o, cfg.activation, cfg.rational_groups, cfg.rational_m, cfg.rational_n)


def neighbour_kan_max(layer: KANLayer, f_centre, x_centre, f_ref, x_ref, idx) -> torch.Tensor:
    """``layer`` on [centre feature, neighbour feature, neighbour xyz - centre xyz] for every
    neighbour, max-pooled over the neighbours: (B, N, C_out), without building the
    (B, N, k, 2C + 3) concatenation.

    The linear map splits into a per-centre and a per-reference term,
    W [f_i, f_j, x_j - x_i] + b = (W_c f_i - W_x x_i + b) + (W_n f_j + W_x x_j),
    so both are computed once per point and only the second is gathered. Both terms are
    float32 even under autocast: W_x x of absolute coordinates (about 3.5 m) cancels to
    the neighbours' offset only when it is held that finely (``model.precision``).
    """
    C = f_centre.shape[-1]
    W, b = layer.linear.weight, layer.linear.bias
    w_c, w_n, w_x = W[:, :C], W[:, C : 2 * C], W[:, 2 * C :]
    centre = (f_centre @ w_c.T).float() - coordinate_term(x_centre, w_x) + b.float()
    ref = (f_ref @ w_n.T).float() + coordinate_term(x_ref, w_x)
    return layer.activate_max(centre, ref, idx)


@float32_region
def coordinate_term(xyz: torch.Tensor, w_x: torch.Tensor) -> torch.Tensor:
    """xyz (B, N, 3) @ w_x.T (C, 3) -> (B, N, C), in float32."""
    return xyz @ w_x.T


def geometry_input(xyz: torch.Tensor, centred: torch.Tensor, geometry: str) -> torch.Tensor:
    """The encoder's position input (B, N, 3 or 6): centred xyz, absolute xyz, or centred
    xyz with the unit line of sight r_hat = xyz / |xyz| (the radar is at the origin)."""
    if geometry == "centred":
        return centred
    if geometry == "absolute":
        return xyz
    return torch.cat([centred, xyz / xyz.norm(dim=-1, keepdim=True).clamp(min=1e-6)], dim=-1)


class KANBlock(nn.Module):
    """Gather k neighbours in xyz, KAN layer on [centre, neighbour, relative xyz] per
    neighbour, max-pool, residual, LayerNorm, ReLU. (B, N, C) -> (B, N, C)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.k = cfg.k_encoder
        self.layer = kan_layer(cfg, 2 * cfg.width + 3, cfg.width)
        self.norm = nn.LayerNorm(cfg.width)

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        h = neighbour_kan_max(self.layer, feat, xyz, feat, xyz, idx)
        return torch.relu(self.norm(feat + h))


class GlobalAttention(nn.Module):
    """Multi-head self-attention over all points of a frame, with residual and LayerNorm.
    The projections are those of an ``nn.MultiheadAttention``; the attention itself runs
    through ``scaled_dot_product_attention`` (a fused kernel, same result)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.heads = cfg.heads
        self.attn = nn.MultiheadAttention(cfg.width, cfg.heads, batch_first=True)
        self.norm = nn.LayerNorm(cfg.width)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        B, N, C = feat.shape
        qkv = F.linear(feat, self.attn.in_proj_weight, self.attn.in_proj_bias)
        q, k, v = qkv.view(B, N, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, N, C)
        return self.norm(feat + self.attn.out_proj(out))


class Encoder(nn.Module):
    """xyz (B, N, 3) [+ features (B, N, F)] -> point features (B, N, width)."""

    def __init__(self, cfg: ModelConfig, n_features: int = 2):
        super().__init__()
        self.cfg = cfg
        in_dim = (6 if cfg.input_geometry == "centred_rhat" else 3) + (n_features if cfg.use_features else 0)
        self.project = kan_layer(cfg, in_dim, cfg.width)
        self.blocks = nn.ModuleList(KANBlock(cfg) for _ in range(cfg.blocks))
        self.attention = GlobalAttention(cfg)

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None, centre: torch.Tensor) -> torch.Tensor:
        x = xyz - centre
        if self.cfg.use_features and features is None:
            raise ValueError(
                "this model takes per-point features (use_features=True): pass [velocity, power] "
                "or build it with use_features=False"
            )
        parts = [geometry_input(xyz, x, self.cfg.input_geometry)]
        if self.cfg.use_features:
            parts.append(features)
        feat = self.project(torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0])
        idx = knn(xyz, xyz, self.cfg.k_encoder)  # one neighbour search serves all blocks
        for block in self.blocks:
            feat = block(x, feat, idx)
        return self.attention(feat)
