"""The rational KAN activation and KAN layers.

phi(x) = SiLU(x) + w * P(x) / sqrt(1 + Q(x)^2), P = sum_{i=0..m} a_i x^i,
Q = sum_{j=1..n} b_j x^j, with coefficients shared by groups of channels. The fast path
is a ``torch.autograd.Function`` with Horner evaluation and a hand-written backward that
saves only x, run by one of three kernels (``kernels.backend_for``): fused C++ on the CPU,
``torch.compile`` elsewhere, or plain PyTorch ops. ``rational_reference`` is the plain
autograd formula they are all tested against.
Both always compute in float32 or wider (x^5 overflows half precision).
"""

from __future__ import annotations

import warnings

import torch
import torch.nn as nn
import torch.nn.functional as F

from diff_model.model.kernels import backend_for, cpp_extension
from diff_model.model.neighbors import gather
from diff_model.model.precision import autocast_kind


def _grouped(x: torch.Tensor, groups: int) -> torch.Tensor:
    """(..., C) -> (M, G, C/G)."""
    C = x.shape[-1]
    return x.reshape(-1, groups, C // groups)


def rational_reference(x: torch.Tensor, a: torch.Tensor, b: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Reference phi by plain autograd. x (..., C); a (G, m+1); b (G, n); w (G,)."""
    G = a.shape[0]
    xg = _grouped(x, G)
    P = sum(a[None, :, i, None] * xg**i for i in range(a.shape[1]))
    Q = sum(b[None, :, j - 1, None] * xg**j for j in range(1, b.shape[1] + 1))
    out = F.silu(xg) + w[None, :, None] * P / torch.sqrt(1 + Q * Q)
    return out.reshape(x.shape)


def _horner(xg, coef, with_derivative: bool):
    """P(x) = sum_i c_i x^i and optionally P'(x) by Horner; coef (G, K) broadcast to xg (M, G, c)."""
    K = coef.shape[1]
    p = coef[None, :, K - 1, None].expand_as(xg)
    dp = torch.zeros_like(xg) if with_derivative else None
    for i in range(K - 2, -1, -1):
        if with_derivative:
            dp = dp * xg + p
        p = p * xg + coef[None, :, i, None]
    return p, dp


def _forward_math(x, a, b, w):
    """phi(x) by Horner. Pure tensor code, so that torch.compile can fuse it."""
    G = a.shape[0]
    xg = _grouped(x, G)
    P, _ = _horner(xg, a, False)
    q_in, _ = _horner(xg, b, False)  # Q = x * (b1 + b2 x + ... + bn x^(n-1))
    Q = xg * q_in
    out = F.silu(xg) + w[None, :, None] * P * torch.rsqrt(1 + Q * Q)
    return out.reshape(x.shape)


def _backward_math(x, a, b, w, grad):
    """Gradients of sum(grad * phi(x)) w.r.t. x, a, b, w, recomputed from x alone."""
    G = a.shape[0]
    xg = _grouped(x, G)
    g = _grouped(grad, G)
    P, dP = _horner(xg, a, True)
    q_in, dq_in = _horner(xg, b, True)
    Q = xg * q_in
    dQ = q_in + xg * dq_in
    s = torch.rsqrt(1 + Q * Q)
    s3 = s * s * s
    sig = torch.sigmoid(xg)
    wv = w[None, :, None]
    grad_x = g * (sig * (1 + xg * (1 - sig)) + wv * (dP * s - P * Q * dQ * s3))
    gP = g * wv * s  # dL/dP per element
    gQ = -g * wv * P * Q * s3  # dL/dQ per element
    ga, gb = [], []
    xp = torch.ones_like(xg)
    for i in range(max(a.shape[1], b.shape[1] + 1)):
        if i < a.shape[1]:
            ga.append((gP * xp).sum(dim=(0, 2)))
        if 1 <= i <= b.shape[1]:
            gb.append((gQ * xp).sum(dim=(0, 2)))
        xp = xp * xg
    grad_w = (g * P * s).sum(dim=(0, 2))
    return grad_x.reshape(x.shape), torch.stack(ga, 1), torch.stack(gb, 1), grad_w


_COMPILED: dict[str, object] = {}
_EAGER = {"forward": _forward_math, "backward": _backward_math}


#: The compiled kernels that have run once: after that, their errors (out of memory, a
#: device assert) are the run's, not a missing compiler's.
_PROVEN: set[str] = set()


def _compiled(name: str):
    fn = _COMPILED.get(name)
    if fn is None:
        try:
            fn = torch.compile(_EAGER[name], dynamic=True)
        except Exception as exc:  # no compiler backend: stay eager
            fn = _fall_back(name, exc)
        _COMPILED[name] = fn
    return fn


def _fall_back(name: str, exc: BaseException):
    """The eager kernel for good, with one warning naming why the compiled one failed."""
    reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
    warnings.warn(f"the compiled rational {name} kernel failed at its first call ({reason}); running eager")
    _COMPILED[name] = _EAGER[name]
    return _EAGER[name]


def _call(name, *args):
    backend = backend_for(args[0])
    if backend == "cpp":
        mod = cpp_extension()
        return mod.rational_forward(*args) if name == "forward" else tuple(mod.rational_backward(*args))
    if backend == "compiled":
        fn = _compiled(name)
        if name in _PROVEN or fn is _EAGER[name]:
            return fn(*args)
        try:
            out = fn(*args)
        except torch.OutOfMemoryError:
            raise
        except Exception as exc:  # a compile failure at the first call (no toolchain)
            return _fall_back(name, exc)(*args)
        _PROVEN.add(name)
        return out
    return _EAGER[name](*args)


class _RationalFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, a, b, w):
        ctx.save_for_backward(x, a, b, w)  # only x (and the tiny coefficients) is kept
        return _call("forward", x, a, b, w)

    @staticmethod
    def backward(ctx, grad):
        x, a, b, w = ctx.saved_tensors
        return _call("backward", x, a, b, w, grad.contiguous())


class _NeighbourMaxFn(torch.autograd.Function):
    """The fused C++ neighbour block (see ``KANLayer.activate_max``); saves the inputs and
    the argmax, never the (B, N, k, C) neighbour tensor. ``affine`` (2, C) stacks the
    layer norm's weight and bias."""

    @staticmethod
    def forward(ctx, centre, ref, idx, affine, a, b, w, eps):
        gamma, beta = affine.unbind(0)
        out, amax = cpp_extension().neighbour_forward(centre, ref, idx, gamma, beta, a, b, w, eps)
        ctx.save_for_backward(centre, ref, idx, gamma, beta, a, b, w, amax)
        ctx.eps = eps
        return out

    @staticmethod
    def backward(ctx, grad):
        *inputs, amax = ctx.saved_tensors
        g = cpp_extension().neighbour_backward(*inputs, ctx.eps, amax, grad.contiguous())
        g_centre, g_ref, g_gamma, g_beta, g_a, g_b, g_w = g
        return g_centre, g_ref, None, torch.stack((g_gamma, g_beta)), g_a, g_b, g_w, None


def _float32_or_wider(fn, *tensors):
    """fn(*tensors) computed in float32 at least (with autocast off), returned in the
    first tensor's dtype. Plain float32 tensors outside autocast, the common case, go
    straight through: the casts and the context cost more than a small kernel."""
    x = tensors[0]
    kind = autocast_kind(x.device)
    if all(t.dtype == torch.float32 for t in tensors) and not torch.is_autocast_enabled(kind):
        return fn(*tensors)
    dt = torch.promote_types(x.dtype, torch.float32)
    with torch.autocast(device_type=kind, enabled=False):
        out = fn(*(t.to(dt) for t in tensors))
    return out.to(x.dtype)


def rational(x: torch.Tensor, a: torch.Tensor, b: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """phi(x) with the explicit backward; computed in float32 at least, returned in x's dtype."""
    return _float32_or_wider(_RationalFn.apply, x, a, b, w)


class Rational(nn.Module):
    """Learnable rational activation on the last axis of (..., channels)."""

    def __init__(self, channels: int, groups: int = 8, m: int = 5, n: int = 4):
        super().__init__()
        if channels % groups:
            raise ValueError(f"channels ({channels}) must be divisible by groups ({groups})")
        self.groups = groups
        a = torch.zeros(groups, m + 1)
        a[:, 1] = 1.0  # P starts as the identity ...
        b = torch.zeros(groups, n)
        b[:, 0] = 0.1  # ... and Q away from zero, so that b receives gradient
        self.a = nn.Parameter(a)
        self.b = nn.Parameter(b)
        self.w = nn.Parameter(torch.zeros(groups))  # phi starts as SiLU

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return rational(x, self.a, self.b, self.w)


def inference_fast_path(x: torch.Tensor) -> bool:
    """Whether an inference-only C++ row kernel may run on x: no autograd graph is being
    recorded, and x is on the CPU with the C++ kernels chosen (``kernels.backend_for``)."""
    return not torch.is_grad_enabled() and backend_for(x) == "cpp"


def linear_silu(linear: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """SiLU(linear(x)) (..., out) for x (..., in). At inference on the CPU with the C++
    kernels one pass per row (``linear_silu_forward``): the decoder's 3 -> c_dim flow
    projection writes 64x more than it reads, so its two ops cost two passes over the wide
    output."""
    if inference_fast_path(x):
        return _float32_or_wider(cpp_extension().linear_silu_forward, x, linear.weight, linear.bias)
    return F.silu(linear(x))


#: The unfused neighbour block at inference works through centres in blocks of at most
#: this many bytes of (B, n, k, C) activations, so that the peak stays bounded however
#: large N is (the backward of training needs the whole tensor and keeps it).
UNFUSED_BLOCK_BYTES = 32 << 20


class KANLayer(nn.Module):
    """Linear -> LayerNorm -> rational activation (``activation='kan'``) or SiLU ('mlp')."""

    def __init__(self, in_dim: int, out_dim: int, activation: str = "kan", groups: int = 8, m: int = 5, n: int = 4):
        super().__init__()
        self.linear = nn.Linear(in_dim, out_dim)
        self.norm = nn.LayerNorm(out_dim)
        if activation == "kan":
            self.act = Rational(out_dim, groups, m, n)
        elif activation == "mlp":
            self.act = nn.SiLU()
        else:
            raise ValueError(f"unknown activation '{activation}' (kan or mlp)")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.activate(self.linear(x))

    def activate(self, h: torch.Tensor) -> torch.Tensor:
        """LayerNorm and activation of an already linear-mapped input (..., C). At inference
        on the CPU with the C++ kernels, one fused pass per row (``norm_rational_forward``)."""
        if isinstance(self.act, Rational) and inference_fast_path(h):
            norm, act = self.norm, self.act

            def fused(x, gamma, beta, a, b, w):
                return cpp_extension().norm_rational_forward(x, gamma, beta, a, b, w, norm.eps)

            return _float32_or_wider(fused, h, norm.weight, norm.bias, act.a, act.b, act.w)
        return self.act(self.norm(h))

    def activate_max(self, centre: torch.Tensor, ref: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """max_j activate(centre[b, i] + ref[b, idx[b, i, j]]): centre (B, N, C), ref (B, M, C),
        idx (B, N, k) -> (B, N, C). On the CPU with the C++ kernel (and the rational
        activation) one fused pass per row, so the (B, N, k, C) tensor is never built."""
        if isinstance(self.act, Rational) and idx.shape[-1] > 0 and backend_for(centre) == "cpp":
            norm, act = self.norm, self.act

            def fused(c, r, affine, a, b, w):
                return _NeighbourMaxFn.apply(c, r, idx, affine, a, b, w, norm.eps)

            affine = torch.stack((norm.weight, norm.bias))
            return _float32_or_wider(fused, centre, ref, affine, act.a, act.b, act.w)
        return self.activate_max_unfused(centre, ref, idx)

    def activate_max_unfused(self, centre: torch.Tensor, ref: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """``activate_max`` by gather, LayerNorm, activation and max (any device, any
        activation). With gradients it builds the (B, N, k, C) tensor, which the backward
        needs; without (inference), it works through blocks of centres so that no block
        exceeds UNFUSED_BLOCK_BYTES."""
        if torch.is_grad_enabled() and (
            centre.requires_grad or ref.requires_grad or any(p.requires_grad for p in self.parameters())
        ):
            return self.activate(centre.unsqueeze(2) + gather(ref, idx)).max(dim=2).values
        B, N, k = idx.shape
        per_centre = B * k * centre.shape[-1] * max(centre.element_size(), 4)
        step = max(1, UNFUSED_BLOCK_BYTES // max(per_centre, 1))
        if step >= N:
            return self.activate(centre.unsqueeze(2) + gather(ref, idx)).max(dim=2).values
        return torch.cat(
            [
                self.activate(centre[:, s : s + step].unsqueeze(2) + gather(ref, idx[:, s : s + step]))
                .max(dim=2)
                .values
                for s in range(0, N, step)
            ],
            dim=1,
        )
