"""Baselines behind one predict interface: ``predict(sample) -> flow (N, 3)`` in metres,
where ``sample`` is a shard sample dict. Evaluated by the same metrics code as DiFF."""
from __future__ import annotations

import numpy as np


class ZeroFlow:
    name = "zero"

    def predict(self, sample: dict) -> np.ndarray:
        return np.zeros_like(sample["pc1"], dtype=np.float64)


class DopplerPrior:
    """The measured Doppler prior alone (alpha * sigma * v / C along the line of sight)."""

    name = "doppler"

    def predict(self, sample: dict) -> np.ndarray:
        return np.asarray(sample["prior_doppler"], np.float64)


class NearestTarget:
    """Flow to the nearest point of the target cloud."""

    name = "nearest"

    def predict(self, sample: dict) -> np.ndarray:
        from scipy.spatial import cKDTree

        p, q = np.asarray(sample["pc1"], np.float64), np.asarray(sample["pc2"], np.float64)
        _, idx = cKDTree(q).query(p)
        return q[idx] - p


UNTRAINED = {"zero": ZeroFlow, "doppler": DopplerPrior, "nearest": NearestTarget}


# ---------------------------------------------------------------------------
# FLOT (Puy, Boulch, Marlet, ECCV 2020), written from the paper's description:
# SetConv features on a kNN graph, an unbalanced entropic optimal transport between
# the clouds solved by a few Sinkhorn iterations (learned entropy and mass
# parameters), a flow read off the transport plan, then a residual refinement.
# ---------------------------------------------------------------------------
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402

from .neighbors import gather, knn  # noqa: E402


class SetConv(nn.Module):
    """Per point: MLP on [neighbour feature, neighbour xyz - xyz] over k neighbours, max-pool."""

    def __init__(self, in_dim: int, out_dim: int, k: int = 16):
        super().__init__()
        self.k = k
        self.mlp = nn.Sequential(nn.Linear(in_dim + 3, out_dim), nn.LayerNorm(out_dim), nn.LeakyReLU(0.1),
                                 nn.Linear(out_dim, out_dim))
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
        self.log_epsilon = nn.Parameter(torch.tensor(-3.0))   # entropy: exp(.) + 0.03
        self.log_gamma = nn.Parameter(torch.tensor(-3.0))     # mass regularisation
        self.iters = sinkhorn_iters
        self.flow_scale_m = 0.05

    def embed(self, xyz):
        idx = knn(xyz, xyz, self.k)
        f = xyz - xyz.mean(dim=1, keepdim=True)
        for layer in self.features:
            f = layer(xyz, f, idx)
        return torch.nn.functional.normalize(f, dim=-1)

    def transport(self, f1, f2, xyz1, xyz2, support_m: float = 0.5):
        """Unbalanced Sinkhorn plan (B, N, M) on the cost 1 - cos(f1, f2), restricted to
        target points within ``support_m`` of each source point."""
        eps = torch.exp(self.log_epsilon) + 0.03
        gamma = torch.exp(self.log_gamma)
        cost = 1.0 - f1 @ f2.transpose(1, 2)
        support = (torch.cdist(xyz1, xyz2) < support_m).float()
        K = torch.exp(-cost / eps) * support
        N, M = K.shape[1], K.shape[2]
        a = torch.full((K.shape[0], N, 1), 1.0 / N, device=K.device)
        b = torch.full((K.shape[0], M, 1), 1.0 / M, device=K.device)
        power = gamma / (gamma + eps)
        u = torch.ones_like(a)
        v = torch.ones_like(b)
        for _ in range(self.iters):
            u = (a / (K @ v + 1e-8)) ** power
            v = (b / (K.transpose(1, 2) @ u + 1e-8)) ** power
        return u * K * v.transpose(1, 2)

    def forward(self, xyz1, xyz2):
        f1, f2 = self.embed(xyz1), self.embed(xyz2)
        T = self.transport(f1, f2, xyz1, xyz2)
        mass = T.sum(dim=-1, keepdim=True)
        coarse = (T @ xyz2) / (mass + 1e-8) - xyz1
        coarse = torch.where(mass > 1e-8, coarse, torch.zeros_like(coarse))
        idx = knn(xyz1, xyz1, self.k)
        h = coarse / self.flow_scale_m
        for layer in self.refine:
            h = layer(xyz1, h, idx)
        return coarse + self.head(h) * self.flow_scale_m


def flot_loss(net, batch: dict) -> torch.Tensor:
    """Mean end-point error over valid points (the FLOT training loss)."""
    pred = net(batch["pc1"], batch["pc2"])
    err = torch.linalg.norm(pred - batch["flow"], dim=-1)
    mask = batch["flow_valid"].float()
    return (err * mask).sum() / mask.sum().clamp(min=1.0)


class FLOTPredictor:
    """A trained FLOT behind the predict interface."""

    name = "flot"

    def __init__(self, model: FLOT, device="cpu"):
        self.model, self.device = model.eval(), torch.device(device)

    @torch.no_grad()
    def predict(self, sample: dict) -> np.ndarray:
        p1 = torch.as_tensor(np.asarray(sample["pc1"]), dtype=torch.float32, device=self.device)[None]
        p2 = torch.as_tensor(np.asarray(sample["pc2"]), dtype=torch.float32, device=self.device)[None]
        return self.model(p1, p2)[0].double().cpu().numpy()
