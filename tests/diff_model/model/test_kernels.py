"""diff_model.model.kernels: the C++ extension's build name and the kernels that run, equal to the
reference ops."""

import pytest
import torch

from diff_model.model import kan
from diff_model.model.kernels import build_name


def _coeffs(dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(*s, generator=g, dtype=dtype, requires_grad=True) for s in ((8, 6), (8, 4), (8,))]


def test_kernel_build_name_follows_source_and_flags():
    """Two checkouts with different kernels keep separate cached builds: the name changes
    with the source and with the flags, and only with them."""
    base = build_name("int f();", ["-O3"])
    assert base == build_name("int f();", ["-O3"])
    assert base.startswith("mmflow_kan_cpu_")
    assert base != build_name("int g();", ["-O3"])
    assert base != build_name("int f();", ["-O2"])


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["compiled", "cpp"])
def test_fast_kernels_equal_reference(monkeypatch, backend):
    monkeypatch.setenv("MMFLOW_KERNELS", backend)
    if backend == "cpp":
        assert kan.cpp_extension() is not None, "the C++ kernel must build on this machine"
    kan._COMPILED.clear()
    try:
        x = (torch.randn(333, 16) * 2).requires_grad_()
        a, b, w = [c.detach().float().mul(0.3).requires_grad_() for c in _coeffs(seed=3)]
        assert kan.backend_for(x) == backend
        y = kan.rational(x, a, b, w)
        g = torch.randn_like(y)
        grads = torch.autograd.grad(y, (x, a, b, w), g)
        xr = x.detach().requires_grad_()
        ref = kan.rational_reference(xr, a, b, w)
        grads_ref = torch.autograd.grad(ref, (xr, a, b, w), g)
        assert (y - ref).abs().max() <= 1e-5 * max(1.0, ref.abs().max().item())
        for p, r in zip(grads, grads_ref):
            assert (p - r).abs().max() <= 1e-4 * max(1.0, r.abs().max().item())
        x64 = torch.randn(6, 16, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(kan._RationalFn.apply, (x64, *_coeffs()))
    finally:
        kan._COMPILED.clear()
