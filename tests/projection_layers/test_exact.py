"""Exact-boundary variants (``exact=True``) of the soft-max and KL projections."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.distributions import Categorical

from projection_layers import (
    GaussianEntropyKLProjection,
    GaussianKLProjection,
    SoftmaxEntropyProjection,
)
from projection_layers import functional as PF
from tests.gaussians import cov_condition, kl_tol, mean_condition, random_tril, reference_kl

dtypes = st.sampled_from([torch.float32, torch.float64])


def _entropy64(log_p):
    return Categorical(logits=log_p.double()).entropy()


def _amax(t):
    return t.abs().max().item() if t.numel() else 0.0


def _boundary_tol(dtype, n):
    # float64: measured <= 1e-14; float32: the entropy of a float32 distribution is itself only
    # known to ~n ulps of log n (measured <= 5e-6 for n = 1000)
    if dtype == torch.float64:
        return 1e-10
    return 4e-6 * max(1.0, math.log(n))


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(1, 300),
    seed=st.integers(0, 2**31 - 1),
    scale=st.sampled_from([0.0, 0.1, 1.0, 10.0, 1e4]),
    frac=st.floats(-0.5, 1.0),
    dtype=dtypes,
)
def test_softmax_lands_on_the_bound_and_keeps_feasible_rows(n, seed, scale, frac, dtype):
    gen = torch.Generator().manual_seed(seed)
    logits = (torch.randn(32, n, generator=gen, dtype=torch.float64) * scale).to(dtype)
    beta = frac * math.log(n)
    log_p = PF.softmax_entropy_projection(logits, beta, exact=True, method="mixture")
    assert log_p.dtype == dtype and torch.isfinite(log_p).all()
    entropy = _entropy64(log_p)
    tol = _boundary_tol(dtype, n)
    assert (entropy >= beta - tol).all()
    active = PF.softmax_entropy(logits) < beta  # as the layer decides, in its dtype
    assert _amax(entropy[active] - beta) <= tol
    # feasible rows are log_softmax(logits): the fused kernel computes it itself, as
    # (z - max z) - log sum exp(z - max z), so its rounding may differ from torch.log_softmax's by
    # a few ulp of those intermediates (at most 1.7 measured; 8 allowed)
    shifted = (logits - logits.max(-1, keepdim=True).values)[~active]
    ulp = torch.finfo(dtype).eps * (shifted.abs() + math.log(n) + 1.0)
    ref = torch.log_softmax(logits, -1)[~active]
    assert ((log_p[~active] - ref).abs() <= 8 * ulp).all()
    # the exact weight is at least the closed form's, so the entropy is at most the closed form's
    closed = _entropy64(PF.softmax_entropy_projection(logits, beta, method="mixture"))
    assert (entropy[active] <= closed[active] + tol).all()


def test_softmax_closed_form_is_inside_and_exact_is_not():
    logits = torch.tensor([[5.0, 0.0, -1.0, 0.0]], dtype=torch.float64)
    closed = PF.softmax_entropy(PF.softmax_entropy_projection(logits, 1.0, method="mixture"))
    exact = PF.softmax_entropy(
        PF.softmax_entropy_projection(logits, 1.0, exact=True, method="mixture")
    )
    assert closed.item() > 1.0 + 1e-3
    assert exact.item() == pytest.approx(1.0, abs=1e-14)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_softmax_extremes_are_finite(dtype):
    rows = [[1e4, -1e4, 0.0, 3.0], [-1e4, -1e4, -1e4, 1e4], [0.0, 0.0, 0.0, 1e-3], [2.0, 1, 0, -1]]
    logits = torch.tensor(rows, dtype=dtype).requires_grad_(True)
    h = PF.softmax_entropy(logits.detach()).double()
    log_n = math.log(4)
    ulp = torch.finfo(dtype).eps
    for offset in (0.0, 1e-12, 1e-6, 1e-3):
        for beta in (
            torch.full((4,), log_n - offset, dtype=dtype),  # near log n
            (h + offset + 4 * ulp).clamp_max(log_n).to(dtype),  # near the current entropy
        ):
            log_p = PF.softmax_entropy_projection(logits, beta, exact=True, method="mixture")
            assert torch.isfinite(log_p).all()
            assert (_entropy64(log_p) >= beta.double() - _boundary_tol(dtype, 4)).all()
            (g,) = torch.autograd.grad((log_p.exp() * log_p).sum(), logits, create_graph=True)
            (gg,) = torch.autograd.grad(g.square().sum(), logits)
            assert torch.isfinite(g).all() and torch.isfinite(gg).all()


def test_softmax_gradcheck_and_gradgradcheck_float64():
    gen = torch.Generator().manual_seed(0)
    logits = (torch.randn(4, 5, generator=gen, dtype=torch.float64) * 3).requires_grad_(True)
    for beta in (0.1, 1.2, 1.6):  # mixed active / inactive rows, then all active

        def f(z, beta=beta):
            return PF.softmax_entropy_projection(z, beta, exact=True, method="mixture")

        assert torch.autograd.gradcheck(f, (logits,))
        assert torch.autograd.gradgradcheck(f, (logits,))
    beta = torch.tensor([0.3, 1.0, 1.5, 1.59], dtype=torch.float64, requires_grad=True)

    def g(z, b):
        return PF.softmax_entropy_projection(z, b, exact=True, method="mixture")

    assert torch.autograd.gradcheck(g, (logits, beta))
    assert torch.autograd.gradgradcheck(g, (logits, beta))


def test_softmax_forward_mode_matches_reverse_mode():
    gen = torch.Generator().manual_seed(2)
    z = torch.randn(5, generator=gen, dtype=torch.float64) * 3
    w = torch.randn(5, generator=gen, dtype=torch.float64)
    beta = torch.tensor(1.3, dtype=torch.float64)
    assert PF.softmax_entropy(z) < beta  # the bound is active

    def proj(z, b):
        return PF.softmax_entropy_projection(z, b, exact=True, method="mixture")

    def objective(z):
        return (proj(z, beta).exp() * w).sum()

    zr, br = z.clone().requires_grad_(True), beta.clone().requires_grad_(True)
    out = proj(zr, br)
    rows = [torch.autograd.grad(out[i], (zr, br), retain_graph=True) for i in range(5)]
    jac_fwd = torch.func.jacfwd(proj, argnums=(0, 1))(z, beta)
    torch.testing.assert_close(jac_fwd[0], torch.stack([r[0] for r in rows]))
    torch.testing.assert_close(jac_fwd[1], torch.stack([r[1] for r in rows]))
    (g,) = torch.autograd.grad(objective(zr), zr, create_graph=True)
    hess_rev = torch.stack([torch.autograd.grad(g[i], zr, retain_graph=True)[0] for i in range(5)])
    torch.testing.assert_close(torch.func.hessian(objective)(z), hess_rev)


def test_softmax_module_vmap_and_optimisation():
    gen = torch.Generator().manual_seed(1)
    logits = torch.randn(6, 4, generator=gen) * 5
    proj = SoftmaxEntropyProjection(0.8, exact=True, method="mixture")
    assert "exact=True" in repr(proj) and "exact" not in repr(
        SoftmaxEntropyProjection(0.8, method="mixture")
    )
    torch.testing.assert_close(torch.func.vmap(proj)(logits), proj(logits))
    f = torch.tensor([1.0, 0.5, -0.3, 2.0, 0.0])
    z = torch.zeros(5, requires_grad=True)
    proj = SoftmaxEntropyProjection(min_entropy=1.0, exact=True, method="mixture")
    opt = torch.optim.Adam([z], lr=0.2)
    for _ in range(200):
        loss = -(proj(z).exp() * f).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        assert PF.softmax_entropy(proj(z)) >= 1.0 - 1e-6
    assert PF.softmax_entropy(proj(z)).item() == pytest.approx(1.0, abs=1e-6)


def _gauss_inputs(gen, batch, d, dtype, diagonal, mean_scale, log_scale, q_log_scale):
    """q, and parameters around it; small mean_scale makes the mean-keeping case likely."""
    q_mean = torch.randn(batch, d, generator=gen, dtype=dtype)
    mean_param = q_mean + torch.randn(batch, d, generator=gen, dtype=dtype) * mean_scale
    if diagonal:
        q_std = (torch.randn(batch, d, generator=gen, dtype=dtype) * q_log_scale).exp()
        lam = q_std.log() + torch.randn(batch, d, generator=gen, dtype=dtype) * log_scale
        return mean_param, lam, q_mean, q_std
    q_tril = random_tril(gen, (batch,), d, dtype, log_scale=q_log_scale)
    tril = random_tril(gen, (batch,), d, dtype, log_scale=log_scale, off=log_scale)
    tril = q_tril @ tril
    lam = torch.diagonal(tril, dim1=-2, dim2=-1).log()
    return mean_param, torch.tril(tril, -1) + torch.diag_embed(lam), q_mean, q_tril


def _project(kind, exact, mean_p, tril_p, q_mean, q_cov, eps, beta):
    if kind == "entropy_kl":
        return PF.entropy_kl_projection(mean_p, tril_p, q_mean, q_cov, eps, beta, exact=exact)
    return PF.kl_projection(mean_p, tril_p, q_mean, q_cov, eps, exact=exact)


@settings(max_examples=150, deadline=None)
@given(
    d=st.integers(1, 30),
    seed=st.integers(0, 2**31 - 1),
    diagonal=st.booleans(),
    dtype=dtypes,
    kind=st.sampled_from(["entropy_kl", "kl"]),
    eps=st.floats(1e-3, 2.0),
    beta_frac=st.floats(0.0, 0.999),
    mean_scale=st.sampled_from([0.0, 1e-3, 0.05, 1.0]),
    log_scale=st.sampled_from([0.01, 0.1, 0.5, 1.5]),
    q_log_scale=st.sampled_from([0.0, 1.0]),
)
def test_gaussian_lands_on_the_kl_bound(
    d, seed, diagonal, dtype, kind, eps, beta_frac, mean_scale, log_scale, q_log_scale
):
    gen = torch.Generator().manual_seed(seed)
    beta = eps * beta_frac
    inputs = _gauss_inputs(gen, 16, d, dtype, diagonal, mean_scale, log_scale, q_log_scale)
    q_mean, q_cov = inputs[2], inputs[3]
    mean, cov = _project(kind, True, *inputs, eps, beta)
    closed_mean, closed_cov = _project(kind, False, *inputs, eps, beta)
    assert mean.dtype == dtype and torch.isfinite(mean).all() and torch.isfinite(cov).all()
    kl, ent_loss = reference_kl(mean, cov, q_mean, q_cov, diagonal)
    cond_mean = mean_condition(torch.cat([q_mean, mean]), q_cov, diagonal)
    tol = kl_tol(dtype, eps, d, cond_mean, cov_condition(q_cov, diagonal))
    if dtype == torch.float64:
        tol = min(tol, 1e-6)
    assert kl.max() <= eps + tol
    if kind == "entropy_kl":
        assert ent_loss.max() <= beta + tol
    # where the input violates the KL bound (after the entropy step) the result is on it
    if kind == "entropy_kl":
        pre_mean, pre_cov = PF.entropy_kl_projection(*inputs, 1e30, beta)
    else:
        pre_mean, pre_cov = PF.kl_projection(*inputs, 1e30)
    pre_kl, _ = reference_kl(pre_mean, pre_cov, q_mean, q_cov, diagonal)
    active = pre_kl > eps + tol
    assert _amax(kl[active] - eps) <= tol
    # feasible rows are the closed form's (the input), bit for bit
    feasible = pre_kl < eps - tol
    assert torch.equal(mean[feasible], closed_mean[feasible])
    assert torch.equal(cov[feasible], closed_cov[feasible])


def _inside_case(dtype, diagonal, d=3, batch=4):
    """Means close to q's and covariances far from it: the closed form keeps the mean and lands
    strictly inside the KL bound."""
    gen = torch.Generator().manual_seed(3)
    q_mean = torch.randn(batch, d, generator=gen, dtype=dtype)
    mean_p = q_mean + 0.01 * torch.randn(batch, d, generator=gen, dtype=dtype)
    if diagonal:
        q_cov = torch.rand(batch, d, generator=gen, dtype=dtype) + 0.5
        tril_p = q_cov.log() + torch.randn(batch, d, generator=gen, dtype=dtype)
    else:
        q_cov = random_tril(gen, (batch,), d, dtype)
        tril_p = torch.randn(batch, d, d, generator=gen, dtype=dtype)
    return mean_p, tril_p, q_mean, q_cov


@pytest.mark.parametrize("diagonal", [True, False])
@pytest.mark.parametrize("kind", ["entropy_kl", "kl"])
def test_gaussian_exact_fixes_the_inside_case_and_gradcheck(diagonal, kind):
    mean_p, tril_p, q_mean, q_cov = _inside_case(torch.float64, diagonal)
    eps, beta = 0.1, 0.05
    closed = _project(kind, False, mean_p, tril_p, q_mean, q_cov, eps, beta)
    exact = _project(kind, True, mean_p, tril_p, q_mean, q_cov, eps, beta)
    kl_closed, _ = reference_kl(*closed, q_mean, q_cov, diagonal)
    kl_exact, _ = reference_kl(*exact, q_mean, q_cov, diagonal)
    assert (kl_closed < eps - 1e-3).any(), "the test case must exercise the inside case"
    torch.testing.assert_close(kl_exact, torch.full_like(kl_exact, eps), rtol=0, atol=1e-12)
    torch.testing.assert_close(exact[0], mean_p)  # the mean is kept

    def f(m, t):
        return _project(kind, True, m, t, q_mean, q_cov, eps, beta)

    assert torch.autograd.gradcheck(f, (mean_p.requires_grad_(), tril_p.requires_grad_()))


@pytest.mark.parametrize("diagonal", [True, False])
def test_gaussian_exact_matches_closed_form_where_the_mean_moves(diagonal):
    gen = torch.Generator().manual_seed(4)
    inputs = _gauss_inputs(gen, 64, 4, torch.float64, diagonal, 1.0, 0.1, 0.5)
    closed = PF.entropy_kl_projection(*inputs, 0.1, 0.05)
    exact = PF.entropy_kl_projection(*inputs, 0.1, 0.05, exact=True)
    moved = (closed[0] - inputs[0]).abs().amax(-1) > 1e-9
    assert moved.sum() > 32
    torch.testing.assert_close(exact[0][moved], closed[0][moved], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(exact[1][moved], closed[1][moved], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("diagonal", [True, False])
def test_gaussian_extremes_are_finite(dtype, diagonal):
    gen = torch.Generator().manual_seed(5)
    for d in (1, 17, 100):
        batch = 8
        q_mean = torch.zeros(batch, d, dtype=dtype)
        signs = torch.where(torch.rand(batch, d, generator=gen) < 0.5, -1.0, 1.0).to(dtype)
        lam = 20.0 * signs  # log-stds of +-20 relative to q = N(0, I)
        mean_p = 1e-3 * torch.randn(batch, d, generator=gen, dtype=dtype)
        if diagonal:
            q_cov, tril_p = torch.ones(batch, d, dtype=dtype), lam
        else:
            q_cov = torch.eye(d, dtype=dtype).expand(batch, d, d)
            tril_p = torch.diag_embed(lam) + 0.1 * torch.randn(batch, d, d, generator=gen).to(dtype)
        mean_p.requires_grad_(True)
        tril_p.requires_grad_(True)
        for kind in ("entropy_kl", "kl"):
            mean, cov = _project(kind, True, mean_p, tril_p, q_mean, q_cov, 0.1, 0.05)
            assert torch.isfinite(mean).all() and torch.isfinite(cov).all()
            kl, _ = reference_kl(mean.detach(), cov.detach(), q_mean, q_cov, diagonal)
            assert (kl <= 0.1 + 1e-4).all(), (d, kind, kl.max().item())
            g = torch.autograd.grad(mean.sum() + cov.sum(), (mean_p, tril_p))
            assert all(torch.isfinite(t).all() for t in g)


def test_gaussian_modules_and_vmap():
    mean_p, tril_p, q_mean, q_cov = _inside_case(torch.float64, True)
    proj = GaussianEntropyKLProjection(0.1, 0.05, exact=True)
    assert "exact=True" in repr(proj) and "exact" not in repr(GaussianEntropyKLProjection(0.1, 0))
    out = proj(mean_p, tril_p, q_mean, q_cov)
    torch.testing.assert_close(
        out[0],
        PF.entropy_kl_projection(*_inside_case(torch.float64, True), 0.1, 0.05, exact=True)[0],
    )
    vm = torch.func.vmap(proj)(mean_p, tril_p, q_mean, q_cov)
    torch.testing.assert_close(vm[1], out[1])
    kl_proj = GaussianKLProjection(0.1, exact=True)
    kl, _ = reference_kl(*kl_proj(mean_p, tril_p, q_mean, q_cov), q_mean, q_cov, True)
    torch.testing.assert_close(kl, torch.full_like(kl, 0.1), rtol=0, atol=1e-12)
