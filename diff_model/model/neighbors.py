"""k-nearest-neighbour search and gathers shared by the encoder, the cost volume and
the baselines. Memory: on the CPU with the C++ kernel, M distances per thread; otherwise
at most one (chunk, M) distance block per cloud at a time."""

from __future__ import annotations

import torch

from diff_model.model.kernels import backend_for, cpp_extension
from diff_model.model.precision import float32_region

#: Query points per distance block; a (N, N) block is never exceeded for N <= this.
CHUNK = 4096


def knn(query: torch.Tensor, ref: torch.Tensor, k: int, chunk: int = CHUNK) -> torch.Tensor:
    """Indices (B, N, k') of the k' = min(k, M) nearest ``ref`` (B, M, 3) points of each
    ``query`` (B, N, 3) point, nearest first."""
    k = min(k, ref.shape[1])
    if k > 0 and query.shape[1] > 0 and backend_for(query) == "cpp":
        dt = torch.promote_types(query.dtype, torch.float32)
        return cpp_extension().knn_forward(query.detach().to(dt), ref.detach().to(dt), k)
    return _knn_by_distance(query.detach(), ref.detach(), k, chunk)


@float32_region
def _knn_by_distance(query: torch.Tensor, ref: torch.Tensor, k: int, chunk: int) -> torch.Tensor:
    """``knn`` through ``torch.cdist`` blocks, in float32, both clouds moved to the
    reference cloud's mean first: cdist expands |q - r|^2 = |q|^2 + |r|^2 - 2 q.r, whose
    rounding at 3.5 m from the radar is millimetres, and at the mean a fraction of that."""
    mean = ref.mean(dim=1, keepdim=True) if ref.shape[1] else torch.zeros_like(ref[:, :1])
    query, ref = query - mean, ref - mean
    out = []
    for s in range(0, query.shape[1], chunk):
        d = torch.cdist(query[:, s : s + chunk], ref)  # (B, n, M)
        out.append(d.topk(k, dim=-1, largest=False, sorted=True).indices)
    return torch.cat(out, dim=1)


def gather(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """values (B, M, C) at idx (B, N, k) -> (B, N, k, C)."""
    B, N, k = idx.shape
    flat = idx.reshape(B, N * k, 1).expand(-1, -1, values.shape[-1])
    return torch.gather(values, 1, flat).reshape(B, N, k, values.shape[-1])
