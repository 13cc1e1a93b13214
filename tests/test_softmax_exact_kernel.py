"""The fused exact soft-max projection kernel (csrc/softmax_exact.cpp) against the eager solver.

The kernel pair ``softmax_exact_forward`` / ``softmax_exact_backward`` is wrapped here in a small
autograd Function and compared with ``PF.softmax_entropy_projection(z, beta, exact=True)`` run
as eager PyTorch (``PROJECTION_LAYERS_KERNELS=0``).

Layouts (layout.h): the forward works on tiles of W rows below kExactRowModeMinD (256 elements
with 512-bit vectors, 512 with 256-bit ones) and along rows above; the backward switches at
kRowModeMinD = 4W (W = 16 or 8 for float32, 8 or 4 for float64). SIZES covers both layouts of
each, full and partial tiles (37 rows), and tail columns for every W.
"""

import math

import pytest
import torch

from projection_layers import _kernels, exact
from projection_layers import functional as PF

SIZES = [1, 2, 3, 7, 8, 9, 15, 16, 17, 31, 32, 33, 63, 64, 65, 100, 255, 256, 257, 263, 513, 519]
ROWS = 37


@pytest.fixture(scope="module")
def kernels():
    module = _kernels.kernels_for(torch.zeros(1))
    assert module is not None and hasattr(module, "softmax_exact_forward")
    return module


def _no_rows(dtype):
    return torch.empty(0, dtype=dtype)


class _Exact(torch.autograd.Function):
    """(logits [rows, n], beta rows or None, beta float) -> (out, v); first order only."""

    @staticmethod
    def forward(ctx, logits, beta_rows, beta, module):
        rows = _no_rows(logits.dtype) if beta_rows is None else beta_rows
        steps = exact.NEWTON_STEPS["softmax"][logits.dtype]
        out, log_r, v, slope = module.softmax_exact_forward(logits.contiguous(), rows, beta, steps)
        ctx.module = module
        ctx.save_for_backward(out, log_r, v, slope)
        return out, v

    @staticmethod
    def backward(ctx, g_out, g_v):
        out, log_r, v, slope = ctx.saved_tensors
        g_out = torch.zeros_like(out) if g_out is None else g_out.contiguous()
        g_v = _no_rows(out.dtype) if g_v is None else g_v.contiguous()
        g_logits, g_beta = ctx.module.softmax_exact_backward(g_out, g_v, out, log_r, v, slope)
        return g_logits, g_beta if ctx.needs_input_grad[1] else None, None, None


def _kernel_out(module, z, beta):
    if isinstance(beta, torch.Tensor):
        return _Exact.apply(z, beta, 0.0, module)[0]
    return _Exact.apply(z, None, float(beta), module)[0]


def _reference(z, beta, monkeypatch):
    with monkeypatch.context() as m:
        m.setattr(_kernels, "_ENABLED", False)
        return PF.softmax_entropy_projection(z, beta, exact=True)


def _value_and_grads(fn, z, beta, g):
    z = z.detach().clone().requires_grad_(True)
    inputs = [z]
    if isinstance(beta, torch.Tensor):
        beta = beta.detach().clone().requires_grad_(True)
        inputs.append(beta)
    y = fn(z, beta)
    grads = torch.autograd.grad(y, inputs, g)
    return y.detach(), grads


def _entropy64(log_p):
    log_p = log_p.double()
    return -(log_p.exp() * log_p).sum(-1)


def _boundary_tol(dtype, n):
    # as tests/test_exact.py: float64 measured <= 1e-14 (asked: 1e-6); float32: the entropy of a
    # float32 distribution is itself only known to ~n ulps of log n
    return 1e-10 if dtype == torch.float64 else 4e-6 * max(1.0, math.log(n))


def _problem(n, dtype, per_row, seed=0):
    gen = torch.Generator().manual_seed(1000 * n + seed)
    z = (torch.randn(ROWS, n, generator=gen, dtype=torch.float64) * 3).to(dtype)
    g = torch.randn(ROWS, n, generator=gen, dtype=torch.float64).to(dtype)
    if per_row:  # in (0, log n): about half of the rows active
        beta = (torch.rand(ROWS, generator=gen, dtype=torch.float64) * math.log(n)).to(dtype)
        beta = beta.clamp_min(torch.finfo(dtype).tiny) if n > 1 else beta
    else:
        beta = 0.7 * math.log(n)
    return z, g, beta


def _assert_close(kernel, reference, dtype):
    (y_k, g_k), (y_r, g_r) = kernel, reference
    assert torch.isfinite(y_k).all() and all(torch.isfinite(t).all() for t in g_k)
    rtol = 1e-9 if dtype == torch.float64 else 1e-4
    torch.testing.assert_close(y_k, y_r, rtol=rtol, atol=rtol)
    for a, b in zip(g_k, g_r, strict=True):
        scale = max(1.0, float(b.abs().max())) if b.numel() else 1.0
        torch.testing.assert_close(a, b, rtol=rtol, atol=rtol * scale)


@pytest.mark.parametrize("per_row", [True, False], ids=["beta_rows", "beta_scalar"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", SIZES)
def test_matches_the_eager_solver(kernels, n, dtype, per_row, monkeypatch):
    z, g, beta = _problem(n, dtype, per_row)
    kernel = _value_and_grads(lambda x, b: _kernel_out(kernels, x, b), z, beta, g)
    reference = _value_and_grads(lambda x, b: _reference(x, b, monkeypatch), z, beta, g)
    _assert_close(kernel, reference, dtype)
    # on the bound where it is active, unchanged elsewhere
    y = kernel[0]
    b = beta if isinstance(beta, torch.Tensor) else torch.full((ROWS,), beta, dtype=dtype)
    active = PF.softmax_entropy(z) < b
    if n > 1 and not per_row:
        assert active.any()
    tol = _boundary_tol(dtype, n)
    err = (_entropy64(y) - b.double()).abs()
    assert err[active].max().item() <= tol if active.any() else True
    eps = torch.finfo(dtype).eps
    log_r = torch.log_softmax(z, -1)  # up to the order of the sum in log-sum-exp
    torch.testing.assert_close(y[~active], log_r[~active], rtol=4 * eps, atol=16 * eps)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", [4, 16, 70, 300])
def test_extreme_logits_are_finite(kernels, n, dtype, monkeypatch):
    gen = torch.Generator().manual_seed(n)
    base = torch.randn(8, n, generator=gen, dtype=torch.float64)
    z = torch.where(base > 0.3, 1e4, torch.where(base < -0.3, -1e4, base)).to(dtype)
    z[0] = -1e4
    z[0, 0] = 1e4  # one-hot
    z[1] = 1e4  # uniform
    z[2, :] = 0.0
    z[2, -1] = 1e-3  # nearly uniform
    g = torch.randn(8, n, generator=gen, dtype=torch.float64).to(dtype)
    log_n = math.log(n)
    h = PF.softmax_entropy(z)
    eps = torch.finfo(dtype).eps
    # Ill-conditioned bounds are only checked for finiteness and feasibility: at beta = log n
    # the root is alpha -> 0, where dv/d beta = -1/(2 (log n - beta)) diverges; at beta a few
    # ulps above H(r), 1 - alpha is set by rounding (kernel and eager differ in it, and even in
    # whether the row is active), and the log-probability of an action with r_i = 0 (a logit
    # of -1e4) is log((1 - alpha)/n). At beta = 1e-3 << log n, 1 - alpha of a one-hot row is
    # set by log n - H(p) to ~eps log n / beta relative (~1e-3 in float32, for kernel and eager
    # alike, e.g. 6e-4 and 7e-5 from the float64 root for n = 64), and the gradients scale with
    # 1/(1 - alpha): compared in float64 only.
    float64 = dtype == torch.float64
    for beta, compare in (
        (torch.full((8,), log_n, dtype=dtype), False),
        (torch.full((8,), log_n * (1 - 1e-6), dtype=dtype), float64),
        ((h + 4 * eps).clamp_max(log_n), False),  # just above the current entropy
        (torch.full((8,), 1e-3, dtype=dtype), float64),
        (0.5 * log_n, True),
    ):
        (y, grads) = kernel = _value_and_grads(lambda x, b: _kernel_out(kernels, x, b), z, beta, g)
        assert torch.isfinite(y).all() and all(torch.isfinite(t).all() for t in grads)
        b = beta if isinstance(beta, torch.Tensor) else torch.full((8,), beta, dtype=dtype)
        assert (_entropy64(y) >= b.double() - _boundary_tol(dtype, n)).all()
        reference = _value_and_grads(lambda x, b: _reference(x, b, monkeypatch), z, beta, g)
        if compare:
            _assert_close(kernel, reference, dtype)


@pytest.mark.parametrize("n", [5, 70, 300])
def test_gradcheck_float64(kernels, n):
    gen = torch.Generator().manual_seed(n)
    z = (torch.randn(6, n, generator=gen, dtype=torch.float64) * 3).requires_grad_(True)
    log_n = math.log(n)
    for beta in (0.2 * log_n, 0.8 * log_n):  # mixed active / inactive rows, then all active
        assert torch.autograd.gradcheck(lambda x, b=beta: _kernel_out(kernels, x, b), (z,))
    beta = (torch.linspace(0.1, 0.99, 6, dtype=torch.float64) * log_n).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x, b: _Exact.apply(x, b, 0.0, kernels), (z, beta))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", [3, 17, 100, 300])
def test_gradient_through_v_matches_the_eager_node(kernels, n, dtype):
    # the backward also takes dL/dv (softmax_entropy_projection itself only uses out)
    z, g, beta = _problem(n, dtype, per_row=True, seed=1)
    u = torch.randn(ROWS, generator=torch.Generator().manual_seed(n), dtype=torch.float64).to(dtype)

    def loss(fn):
        zz, bb = z.clone().requires_grad_(True), beta.clone().requires_grad_(True)
        out, v = fn(zz, bb)[:2]
        return (out, v), torch.autograd.grad((out * g).sum() + (v * u).sum(), (zz, bb))

    (out_k, v_k), grads_k = loss(lambda x, b: _Exact.apply(x, b, 0.0, kernels))
    (out_r, v_r), grads_r = loss(lambda x, b: exact._BoundaryMixture.apply(x, b))
    rtol = 1e-9 if dtype == torch.float64 else 1e-4
    torch.testing.assert_close(v_k, v_r, rtol=rtol, atol=rtol)
    _assert_close((out_k.detach(), grads_k), (out_r.detach(), grads_r), dtype)


def test_empty_and_checks(kernels):
    out, log_r, v, slope = kernels.softmax_exact_forward(
        torch.zeros(0, 5), _no_rows(torch.float32), 1.0, 3
    )
    assert out.shape == (0, 5) and v.shape == (0,)
    g, gb = kernels.softmax_exact_backward(out, _no_rows(torch.float32), out, log_r, v, slope)
    assert g.shape == (0, 5) and gb.shape == (0,)
    with pytest.raises(RuntimeError, match="one entry per row"):
        kernels.softmax_exact_forward(torch.zeros(3, 5), torch.zeros(2), 1.0, 3)
