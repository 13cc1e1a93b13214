"""The fused one-node paths agree with the reference autograd graphs (values and gradients)."""

import math

import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from projection_layers import entropy as entropy_mod
from projection_layers import functional as PF
from projection_layers import softmax as softmax_mod


def _grad(fn, x, g):
    x = x.detach().clone().requires_grad_(True)
    y = fn(x)
    (gx,) = torch.autograd.grad(y, x, g)
    return y.detach(), gx


@settings(max_examples=80, deadline=None)
@given(
    n=st.integers(1, 64),
    seed=st.integers(0, 2**31 - 1),
    scale=st.sampled_from([0.1, 1.0, 10.0, 1e4]),
    frac=st.floats(-0.2, 1.0),
    dtype=st.sampled_from([torch.float32, torch.float64]),
)
# found by CI: alpha within 1e-2 of 1 and logits of ~30, where the backward once took log p as
# z - (max + log sum exp), whose rounding the 1 / (1 - alpha) in dH amplified
@example(n=7, seed=0, scale=10.0, frac=0.0078125, dtype=torch.float32)
def test_softmax_fast_matches_reference(n, seed, scale, frac, dtype):
    gen = torch.Generator().manual_seed(seed)
    z = (torch.randn(3, 5, n, generator=gen, dtype=torch.float64) * scale).to(dtype)
    g = torch.randn(3, 5, n, generator=gen, dtype=torch.float64).to(dtype)
    beta = frac * math.log(n)
    y_fast, g_fast = _grad(lambda x: PF.softmax_entropy_projection(x, beta), z, g)
    y_ref, g_ref = _grad(lambda x: softmax_mod._reference(x, beta), z, g)
    assert torch.isfinite(g_fast).all()
    tol = dict(rtol=1e-9, atol=1e-9) if dtype == torch.float64 else dict(rtol=1e-4, atol=1e-4)
    if dtype == torch.float32:
        # rows with 1 - alpha < 1e-3 amplify rounding by more than 1e3 in any implementation (the
        # float32 results of the two then differ in their third digit): float64 covers them
        log_p = torch.log_softmax(z.double(), -1)
        alpha, active, _ = softmax_mod.softmax_mixture_weight(log_p, beta)
        ok = ~(active & (1 - alpha < 1e-3))
        y_fast, y_ref, g_fast, g_ref = (t[ok] for t in (y_fast, y_ref, g_fast, g_ref))
    torch.testing.assert_close(y_fast, y_ref, **tol)
    torch.testing.assert_close(g_fast, g_ref, **tol)


def test_softmax_fast_broadcasts_per_state_bounds():
    z = torch.randn(4, 6, dtype=torch.float64) * 4
    beta = torch.linspace(0.1, 1.7, 4, dtype=torch.float64)
    g = torch.randn(4, 6, dtype=torch.float64)
    y_fast, g_fast = _grad(lambda x: PF.softmax_entropy_projection(x, beta), z, g)
    y_ref, g_ref = _grad(lambda x: softmax_mod._reference(x, beta), z, g)
    torch.testing.assert_close(y_fast, y_ref)
    torch.testing.assert_close(g_fast, g_ref)


@settings(max_examples=60, deadline=None)
@given(
    d=st.integers(1, 40),
    seed=st.integers(0, 2**31 - 1),
    c=st.floats(-30, 30),
    equality=st.booleans(),
)
def test_entropy_diag_fast_matches_reference(d, seed, c, equality):
    gen = torch.Generator().manual_seed(seed)
    lam = torch.randn(7, d, generator=gen, dtype=torch.float64) * 2
    g = torch.randn(7, d, generator=gen, dtype=torch.float64)
    y_fast, g_fast = _grad(lambda x: PF.entropy_projection_diag(x, c, equality), lam, g)
    y_ref, g_ref = _grad(lambda x: entropy_mod.projected_log_std(x, c, equality).exp(), lam, g)
    torch.testing.assert_close(y_fast, y_ref)
    torch.testing.assert_close(g_fast, g_ref)
