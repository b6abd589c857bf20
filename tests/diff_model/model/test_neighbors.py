"""diff_model.model.neighbors: kNN against brute force on every backend."""

import pytest
import torch

from diff_model.model.neighbors import knn


@pytest.mark.parametrize("backend", ["eager", "cpp"])
def test_knn_matches_brute_force(monkeypatch, backend):
    """Both searches (chunked cdist + topk, the C++ kernel) against a float64 sort: the
    same sorted distances, k clipped to M, chunking across the query axis."""

    monkeypatch.setenv("MMFLOW_KERNELS", backend)
    g = torch.Generator().manual_seed(0)
    q, r = torch.randn(2, 70, 3, generator=g), torch.randn(2, 45, 3, generator=g)
    d = torch.cdist(q.double(), r.double())
    for k, chunk in ((7, 32), (45, 4096), (60, 16)):
        idx = knn(q, r, k, chunk=chunk)
        kk = min(k, 45)
        assert idx.shape == (2, 70, kk) and idx.dtype == torch.int64
        assert torch.allclose(d.gather(2, idx), d.sort(dim=-1).values[..., :kk], atol=1e-6)
    twins = torch.zeros(1, 5, 3)  # all equidistant: every index exactly once
    assert sorted(knn(twins, twins, 5)[0, 0].tolist()) == [0, 1, 2, 3, 4]
