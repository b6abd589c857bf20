"""diff_model.model.kan: the rational activation (its autograd function, reference values, float32
for half inputs, the SiLU start), the KAN layers and the fused neighbour block, against their
references on every kernel."""

import pytest
import torch

from diff_model.model import kan
from diff_model.model.encoder import neighbour_kan_max
from diff_model.model.neighbors import gather, knn


def _coeffs(dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(*s, generator=g, dtype=dtype, requires_grad=True) for s in ((8, 6), (8, 4), (8,))]


def _neighbour_layer(C, G, seed=0):
    torch.manual_seed(seed)
    layer = kan.KANLayer(C, C, groups=G)
    with torch.no_grad():
        layer.act.w.fill_(0.7)
        layer.act.a.normal_(0, 0.3)
        layer.act.b.normal_(0, 0.3)
        layer.norm.weight.normal_(1, 0.2)
        layer.norm.bias.normal_(0, 0.2)
    return layer


def test_rational_gradcheck_float64():
    x = torch.randn(5, 16, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(kan._RationalFn.apply, (x, *_coeffs()))


def test_rational_matches_reference_values_and_grads():
    x = torch.randn(40, 32, requires_grad=True)
    a, b, w = [c.detach().float().requires_grad_() for c in _coeffs()]
    y = kan.rational(x, a, b, w)
    g = torch.randn_like(y)
    grads = torch.autograd.grad(y, (x, a, b, w), g)
    y_ref = kan.rational_reference(x, a, b, w)
    grads_ref = torch.autograd.grad(y_ref, (x, a, b, w), g)
    assert (y - y_ref).abs().max() < 1e-5
    for p, r in zip(grads, grads_ref):
        assert torch.allclose(p, r, rtol=1e-4, atol=1e-4)


def test_rational_computes_in_float32_for_half_inputs():
    x = torch.full((4, 8), 12.0, dtype=torch.float16)  # x^5 = 248832 overflows float16
    a = torch.zeros(8, 6)
    a[:, 1], a[:, 5] = 1.0, 1e-4
    b = torch.zeros(8, 4)
    b[:, 0] = 0.1
    w = torch.ones(8)
    out = kan.rational(x, a, b, w)
    assert out.dtype == torch.float16 and torch.isfinite(out).all()
    assert torch.allclose(out.float(), kan.rational(x.float(), a, b, w), rtol=1e-3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.isfinite(kan.rational(x.bfloat16(), a, b, w)).all()


def test_rational_starts_as_silu():
    r = kan.Rational(16)
    x = torch.randn(10, 16)
    assert torch.allclose(r(x), torch.nn.functional.silu(x))


def test_neighbour_kan_equals_the_concatenated_layer():

    torch.manual_seed(0)
    layer = kan.KANLayer(2 * 8 + 3, 16, groups=4)
    with torch.no_grad():
        layer.act.w.fill_(0.7)
    x1, x2 = torch.randn(2, 30, 3), torch.randn(2, 25, 3)
    f1, f2 = torch.randn(2, 30, 8), torch.randn(2, 25, 8)
    idx = knn(x1, x2, 5)
    nb = gather(f2, idx)
    full = layer(torch.cat([f1.unsqueeze(2).expand_as(nb), nb, gather(x2, idx) - x1.unsqueeze(2)], dim=-1))
    assert torch.allclose(neighbour_kan_max(layer, f1, x1, f2, x2, idx), full.max(dim=2).values, atol=1e-5)


@pytest.mark.parametrize("C,G,k", [(16, 4, 5), (64, 8, 24), (24, 8, 1)])
def test_fused_neighbour_block_equals_unfused(monkeypatch, C, G, k):
    """The C++ LayerNorm-rational-max kernel against gather + LayerNorm + rational + max,
    values and every gradient, with N != M and a batch of 3."""

    assert kan.cpp_extension() is not None, "the C++ kernel must build on this machine"
    layer = _neighbour_layer(C, G)
    centre = torch.randn(3, 40, C, requires_grad=True)
    ref = torch.randn(3, 33, C, requires_grad=True)
    idx = knn(torch.randn(3, 40, 3), torch.randn(3, 33, 3), k)
    params = [centre, ref, layer.norm.weight, layer.norm.bias, layer.act.a, layer.act.b, layer.act.w]
    g = torch.randn(3, 40, C)
    results = {}
    for backend in ("eager", "cpp"):
        monkeypatch.setenv("MMFLOW_KERNELS", backend)
        y = layer.activate_max(centre, ref, idx)
        results[backend] = (y, torch.autograd.grad(y, params, g))
    (y_ref, g_ref), (y, grads) = results["eager"], results["cpp"]
    assert (y - y_ref).abs().max() <= 1e-5 * max(1.0, y_ref.abs().max().item())
    for p, r in zip(grads, g_ref):
        assert (p - r).abs().max() <= 1e-4 * max(1.0, r.abs().max().item())


@pytest.mark.slow
def test_fused_neighbour_block_gradcheck_float64():

    assert kan.cpp_extension() is not None
    torch.manual_seed(1)
    C, G = 8, 4
    centre = torch.randn(2, 7, C, dtype=torch.float64, requires_grad=True)
    ref = torch.randn(2, 6, C, dtype=torch.float64, requires_grad=True)
    idx = knn(torch.randn(2, 7, 3), torch.randn(2, 6, 3), 3)
    affine = torch.stack((1 + 0.2 * torch.randn(C, dtype=torch.float64), 0.2 * torch.randn(C, dtype=torch.float64)))
    affine.requires_grad_()  # the layer norm's weight and bias
    a, b, w = [c.detach().mul(0.3).requires_grad_() for c in _coeffs(torch.float64, seed=2)]
    a, b, w = a[:G], b[:G], w[:G]

    def fn(*t):
        return kan._NeighbourMaxFn.apply(t[0], t[1], idx, *t[2:], 1e-5)

    assert torch.autograd.gradcheck(fn, (centre, ref, affine, a, b, w))
    bad = idx.clone()
    bad[0, 0, 0] = 6  # ref has 6 rows
    with pytest.raises(RuntimeError, match="out of range"):
        kan._NeighbourMaxFn.apply(centre, ref, bad, affine, a, b, w, 1e-5)


@pytest.mark.parametrize("dtype,m,n", [(torch.float32, 5, 4), (torch.float32, 3, 2), (torch.float64, 5, 4)])
def test_inference_row_kernels_equal_the_ops(monkeypatch, dtype, m, n):
    """The inference-only C++ row kernels (LayerNorm + rational, linear + SiLU) against
    the plain ops, at the compiled degrees (5, 4), at runtime degrees and in float64; with
    gradients recorded, the ops run (and the gradients flow)."""
    assert kan.cpp_extension() is not None
    torch.manual_seed(0)
    layer = kan.KANLayer(24, 32, "kan", 8, m, n).to(dtype)
    lin = torch.nn.Linear(3, 40).to(dtype)
    with torch.no_grad():
        for t in (layer.norm.weight, layer.norm.bias, layer.act.a, layer.act.b, layer.act.w):
            t.normal_(0, 0.5)
    h, x = 3 * torch.randn(2, 37, 32, dtype=dtype), torch.randn(2, 37, 3, dtype=dtype)
    with torch.no_grad():
        monkeypatch.setenv("MMFLOW_KERNELS", "eager")
        ref_act, ref_silu = layer.activate(h), torch.nn.functional.silu(lin(x))
        monkeypatch.setenv("MMFLOW_KERNELS", "cpp")
        assert kan.inference_fast_path(h)
        act, silu = layer.activate(h), kan.linear_silu(lin, x)
    assert act.dtype == dtype and silu.shape == (2, 37, 40)
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    assert (act - ref_act).abs().max() <= tol * max(1.0, ref_act.abs().max().item())
    assert (silu - ref_silu).abs().max() <= tol * max(1.0, ref_silu.abs().max().item())
    mod = kan.cpp_extension()
    with pytest.raises(RuntimeError, match="C >= 1"):  # refused, not a division by zero
        mod.norm_rational_forward(
            torch.zeros(3, 0), torch.ones(0), torch.zeros(0), *_coeffs(torch.float32)[:2], torch.zeros(8), 1e-5
        )
    with pytest.raises(RuntimeError, match="K must be at least 1"):
        mod.linear_silu_forward(torch.zeros(3, 0), torch.zeros(4, 0), torch.zeros(4))
    assert not kan.inference_fast_path(h)  # gradients recorded: the ops, whose backward exists
    torch.autograd.grad(layer.activate(h).sum() + kan.linear_silu(lin, x).sum(), [layer.act.a, lin.weight])
