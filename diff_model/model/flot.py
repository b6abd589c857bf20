"""FLOT (Puy, Boulch, Marlet, ECCV 2020), written from the paper's description: SetConv
features on a kNN graph, an unbalanced entropic optimal transport between the clouds
solved by a few Sinkhorn iterations (learned entropy and mass parameters), a flow read
off the transport plan, then a residual refinement. Trained by the same trainer as DiFF
(``method = 'flot'``)."""

from __future__ import annotations

import torch
import torch.nn as nn

from diff_model.data.batch import PairBatch
from diff_model.model.neighbors import gather, knn
from diff_model.model.precision import float32_region

#: The entropy of the transport is exp(log_epsilon) + this: a floor that keeps the
#: Gibbs kernel exp(-cost / eps) from underflowing to all zeros.
MIN_ENTROPY = 0.03
#: Target points farther than this from a source point get no transport mass (m): a
#: person moves centimetres per frame, so this only removes impossible matches.
TRANSPORT_SUPPORT_M = 0.5
#: Added to divisors of the Sinkhorn updates and the mass normalisation.
SINKHORN_EPS = 1e-8


class SetConv(nn.Module):
    """Per point: MLP on [neighbour feature, neighbour xyz - xyz] over k neighbours, max-pool."""

    def __init__(self, in_dim: int, out_dim: int, k: int = 16):
        super().__init__()
        self.k = k
        self.mlp = nn.Sequential(
            nn.Linear(in_dim + 3, out_dim), nn.LayerNorm(out_dim), nn.LeakyReLU(0.1), nn.Linear(out_dim, out_dim)
        )
        self.norm = nn.LayerNorm(out_dim)

    def forward(self, xyz, feat, idx):
        h = torch.cat([gather(feat, idx), gather(xyz, idx) - xyz.unsqueeze(2)], dim=-1)
        return torch.nn.functional.leaky_relu(self.norm(self.mlp(h).max(dim=2).values), 0.1)


class FLOT(nn.Module):
    """xyz1 (B, N, 3), xyz2 (B, M, 3) -> flow (B, N, 3) in metres."""

    def __init__(self, k: int = 16, widths=(32, 64, 128), sinkhorn_iters: int = 3):
        super().__init__()
        self.k = k
        dims = (3,) + tuple(widths)
        self.features = nn.ModuleList(SetConv(dims[i], dims[i + 1], k) for i in range(len(widths)))
        self.refine = nn.ModuleList(SetConv(a, b, k) for a, b in ((3, 32), (32, 64), (64, 64)))
        self.head = nn.Linear(64, 3)
        self.log_epsilon = nn.Parameter(torch.tensor(-3.0))  # entropy: exp(.) + MIN_ENTROPY
        self.log_gamma = nn.Parameter(torch.tensor(-3.0))  # mass regularisation
        self.iters = sinkhorn_iters
        self.flow_scale_m = 0.05

    def embed(self, xyz):
        idx = knn(xyz, xyz, self.k)
        f = xyz - xyz.mean(dim=1, keepdim=True)
        for layer in self.features:
            f = layer(xyz, f, idx)
        return torch.nn.functional.normalize(f, dim=-1)

    def transport(self, f1, f2, xyz1, xyz2, support_m: float = TRANSPORT_SUPPORT_M):
        """Unbalanced Sinkhorn plan (B, N, M) on the cost 1 - cos(f1, f2), restricted to
        target points within ``support_m`` of each source point; in float32 even under
        autocast (``sinkhorn_plan``)."""
        eps = torch.exp(self.log_epsilon) + MIN_ENTROPY
        return sinkhorn_plan(f1, f2, xyz1, xyz2, eps, torch.exp(self.log_gamma), self.iters, support_m)

    def forward(self, xyz1, xyz2):
        f1, f2 = self.embed(xyz1), self.embed(xyz2)
        coarse = transported_flow(self.transport(f1, f2, xyz1, xyz2), xyz1, xyz2)
        idx = knn(xyz1, xyz1, self.k)
        h = coarse / self.flow_scale_m
        for layer in self.refine:
            h = layer(xyz1, h, idx)
        return coarse + self.head(h) * self.flow_scale_m


@float32_region
def sinkhorn_plan(f1, f2, xyz1, xyz2, eps, gamma, iters: int, support_m: float) -> torch.Tensor:
    """The unbalanced Sinkhorn plan (B, N, M) of features f1 (B, N, C), f2 (B, M, C),
    entropy ``eps`` and mass regularisation ``gamma``, over ``iters`` iterations. In
    float32: in fp16 ``SINKHORN_EPS`` is 0, so a point with no target within
    ``support_m`` would divide by zero and make every gradient NaN."""
    cost = 1.0 - f1 @ f2.transpose(1, 2)
    support = (torch.cdist(xyz1, xyz2) < support_m).float()
    K = torch.exp(-cost / eps) * support
    N, M = K.shape[1], K.shape[2]
    a = torch.full((K.shape[0], N, 1), 1.0 / N, device=K.device)
    b = torch.full((K.shape[0], M, 1), 1.0 / M, device=K.device)
    power = gamma / (gamma + eps)
    u = torch.ones_like(a)
    v = torch.ones_like(b)
    for _ in range(iters):
        u = (a / (K @ v + SINKHORN_EPS)) ** power
        v = (b / (K.transpose(1, 2) @ u + SINKHORN_EPS)) ** power
    return u * K * v.transpose(1, 2)


@float32_region
def transported_flow(plan: torch.Tensor, xyz1: torch.Tensor, xyz2: torch.Tensor) -> torch.Tensor:
    """The coarse flow (B, N, 3) a plan (B, N, M) reads off: each source point's
    mass-weighted mean target minus the point, zero where it got no mass; in float32."""
    mass = plan.sum(dim=-1, keepdim=True)
    coarse = (plan @ xyz2) / (mass + SINKHORN_EPS) - xyz1
    return torch.where(mass > SINKHORN_EPS, coarse, torch.zeros_like(coarse))


def flot_loss(net, batch: PairBatch) -> torch.Tensor:
    """Mean end-point error over valid points (the FLOT training loss)."""
    pred = net(batch.pc1, batch.pc2)
    err = torch.linalg.norm(pred - batch.flow, dim=-1)
    mask = batch.flow_valid.float()
    return (err * mask).sum() / mask.sum().clamp(min=1.0)
