"""The level-set KL step: KL <= eps together with a two-sided entropy bound (or an equality)."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import projection_layers.functional as PF

torch.set_num_threads(1)
f64 = torch.float64


def _inputs(gen, b, d, log_scale, spread):
    q_mean = 10**log_scale * torch.randn(b, d, generator=gen, dtype=f64)
    off = 0.3 * torch.randn(b, d, d, generator=gen, dtype=f64)
    diag = torch.exp(torch.randn(b, d, generator=gen, dtype=f64))
    q_tril = 10**log_scale * (torch.tril(off, -1) + torch.diag_embed(diag))
    mean_p = q_mean + spread * 10**log_scale * torch.randn(b, d, generator=gen, dtype=f64)
    tril_p = torch.tril(torch.randn(b, d, d, generator=gen, dtype=f64), -1) * spread
    log_diag = torch.diagonal(q_tril, dim1=-2, dim2=-1).log()
    log_diag = log_diag + spread * torch.randn(b, d, generator=gen, dtype=f64)
    return mean_p, tril_p + torch.diag_embed(log_diag), q_mean, q_tril


@given(
    seed=st.integers(0, 2**31 - 1),
    d=st.integers(1, 12),
    eps=st.floats(1e-3, 5.0),
    log_scale=st.floats(-3.0, 3.0),
    spread=st.floats(0.0, 30.0),
    where=st.floats(0.0, 1.0),
    width=st.floats(0.0, 1.0),
    share=st.floats(0.01, 0.99),
)
@settings(max_examples=150, deadline=None)
def test_kl_and_entropy_band_hold(seed, d, eps, log_scale, spread, where, width, share):
    gen = torch.Generator().manual_seed(seed)
    b = 4
    mean_p, tril_p, q_mean, q_tril = _inputs(gen, b, d, log_scale, spread)
    lo_lim, hi_lim = PF.entropy_change_limits(share * eps, d)
    low = torch.full((b,), min(lo_lim + where * (hi_lim - lo_lim), hi_lim), dtype=f64)
    high = torch.minimum(low + width * (hi_lim - lo_lim), torch.tensor(hi_lim, dtype=f64))
    mean, tril = PF.entropy_band_kl_projection(mean_p, tril_p, q_mean, q_tril, eps, low, high)
    kl = PF.gaussian_kl(mean, tril, q_mean, q_tril)
    loss = PF.gaussian_entropy(q_tril) - PF.gaussian_entropy(tril)
    tol = 1e-9 * max(1.0, eps)
    assert bool((kl <= eps + tol).all()), (kl, eps)
    assert bool((loss >= low - 1e-9).all() and (loss <= high + 1e-9).all()), (loss, low, high)
    assert bool(PF.kl_feasible(mean, tril, q_mean, q_tril, eps).all())


def test_equality_is_exact_and_inside_inputs_are_kept():
    gen = torch.Generator().manual_seed(0)
    mean_p, tril_p, q_mean, q_tril = _inputs(gen, 64, 6, 0.0, 2.0)
    target = torch.linspace(-0.5, 0.5, 64, dtype=f64)
    mean, tril = PF.entropy_band_kl_projection(mean_p, tril_p, q_mean, q_tril, 0.3, target, target)
    loss = PF.gaussian_entropy(q_tril) - PF.gaussian_entropy(tril)
    assert torch.allclose(loss, target, atol=1e-12, rtol=0)
    # q itself, with a band that contains 0, comes back unchanged
    mp, tp = PF.entropy_kl_inverse(q_mean, q_tril)
    zero = torch.zeros(64, dtype=f64)
    mean, tril = PF.entropy_band_kl_projection(mp, tp, q_mean, q_tril, 0.3, zero - 0.1, zero + 0.1)
    assert torch.allclose(mean, q_mean) and torch.allclose(tril, q_tril)


def test_active_kl_lands_on_the_bound_when_the_mean_moves():
    gen = torch.Generator().manual_seed(1)
    mean_p, tril_p, q_mean, q_tril = _inputs(gen, 32, 5, 0.0, 0.0)
    mean_p = q_mean + 5.0  # far away: the mean moves, and the KL ends exactly on eps
    mean, tril = PF.entropy_band_kl_projection(mean_p, tril_p, q_mean, q_tril, 0.1, -0.2, -0.2)
    kl = PF.gaussian_kl(mean, tril, q_mean, q_tril)
    assert torch.allclose(kl, torch.full_like(kl, 0.1), atol=1e-12, rtol=0)


def test_gradients_are_finite():
    gen = torch.Generator().manual_seed(2)
    mean_p, tril_p, q_mean, q_tril = _inputs(gen, 8, 4, 0.0, 3.0)
    mean_p.requires_grad_(True)
    tril_p.requires_grad_(True)
    mean, tril = PF.entropy_band_kl_projection(mean_p, tril_p, q_mean, q_tril, 0.1, -0.1, 0.2)
    (mean.sum() + tril.sum()).backward()
    assert torch.isfinite(mean_p.grad).all() and torch.isfinite(tril_p.grad).all()


def test_limits_and_scale_kl():
    for d in (1, 3, 10, 100):
        for kl in (1e-3, 0.1, 2.0):
            lo, hi = PF.entropy_change_limits(kl, d)
            assert lo < 0 < hi
            assert math.isclose(PF.scale_kl(lo, d), kl, rel_tol=1e-9)
            assert math.isclose(PF.scale_kl(hi, d), kl, rel_tol=1e-9)
    t = torch.tensor([-0.3, 0.0, 0.4], dtype=f64)
    assert torch.allclose(
        PF.scale_kl(t, 7), torch.tensor([PF.scale_kl(float(x), 7) for x in t], dtype=f64)
    )


def test_bad_input_raises():
    q_mean, q_tril = torch.zeros(3, dtype=f64), torch.eye(3, dtype=f64)
    mp, tp = PF.entropy_kl_inverse(q_mean, q_tril)
    with pytest.raises(ValueError, match="low must be <= high"):
        PF.entropy_band_kl_projection(mp, tp, q_mean, q_tril, 0.1, 0.2, 0.1)
    with pytest.raises(ValueError, match="low and high must lie"):
        PF.entropy_band_kl_projection(mp, tp, q_mean, q_tril, 0.1, 0.0, 5.0)
    with pytest.raises(ValueError, match="low and high must be finite"):
        PF.entropy_band_kl_projection(mp, tp, q_mean, q_tril, 0.1, -math.inf, 0.0)
    with pytest.raises(ValueError, match="eps"):
        PF.entropy_band_kl_projection(mp, tp, q_mean, q_tril, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="diagonal q"):
        PF.entropy_band_kl_projection(
            mp, torch.zeros(3, dtype=f64), q_mean, torch.ones(3), 0.1, 0, 0
        )
    with pytest.raises(ValueError, match="kl must be > 0"):
        PF.entropy_change_limits(0.0, 3)
    with pytest.raises(ValueError, match="d must be an int >= 1"):
        PF.entropy_change_limits(0.1, 0)
    with pytest.raises(ValueError, match="max_entropy must be None"):
        PF.entropy_shift(torch.zeros(3), 0.0, equality=True, max_entropy=1.0)


def test_two_sided_entropy_shift():
    lam = torch.tensor([[0.0, 0.0], [2.0, 2.0], [-2.0, -2.0]], dtype=f64)
    c = PF.gaussian_entropy_log_std(torch.zeros(2, dtype=f64))
    shifted = lam + PF.entropy_shift(lam, c - 1.0, max_entropy=c + 1.0).unsqueeze(-1)
    h = PF.gaussian_entropy_log_std(shifted) - c
    assert torch.allclose(h, torch.tensor([0.0, 1.0, -1.0], dtype=f64))
