"""MORE: the quadratic model (cross terms once), the dual, and the bounds (Eqs. 2-3) always hold."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rl.search import MORE
from rl.search.base import standardize
from rl.search.more import fit_quadratic, more_dual, quadratic_features, quadratic_model
from rl.search.samples import whiten
from tests.gaussians import random_spd
from tests.rl.search.returns import sample_returns

torch.set_num_threads(1)
f64 = torch.float64


def test_features_count_cross_terms_once():
    z = torch.tensor([[2.0, 3.0]], dtype=f64)
    torch.testing.assert_close(
        quadratic_features(z), torch.tensor([[1.0, 2.0, 3.0, 4.0, 6.0, 9.0]], dtype=f64)
    )
    # y = z1 z2 is R = [[0, 1/2], [1/2, 0]]: z^T R z = z1 z2 (a doubled cross term would give 1).
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(1, 50, 2, generator=gen, dtype=f64)
    y = z[..., 0] * z[..., 1]
    big_r, r, r0 = fit_quadratic(z, y, ridge=1e-12)
    torch.testing.assert_close(big_r[0], torch.tensor([[0.0, 0.5], [0.5, 0.0]], dtype=f64))
    torch.testing.assert_close(r[0], torch.zeros(2, dtype=f64), atol=1e-9, rtol=0)


@pytest.mark.parametrize("d", [2, 3, 5])
def test_recovers_a_known_quadratic(d):
    gen = torch.Generator().manual_seed(d)
    a = torch.randn(d, d, generator=gen, dtype=f64)
    big_r = 0.5 * (a + a.T)  # indefinite, with cross terms
    r = torch.randn(d, generator=gen, dtype=f64)
    r0 = torch.randn((), generator=gen, dtype=f64)
    q_mean = 3 * torch.randn(d, generator=gen, dtype=f64)
    q_cov = 0.2 * random_spd(gen, d, log_cond=3.0)
    algo = MORE(q_mean, q_cov, seed=0)
    theta = algo.ask(10 * d * d)
    returns = (theta @ big_r * theta).sum(-1) + theta @ r + r0
    est = quadratic_model(
        theta[None], returns[None], q_mean[None], torch.linalg.cholesky(q_cov)[None], ridge=1e-12
    )
    torch.testing.assert_close(est[0][0], big_r, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(est[1][0], r, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(est[2][0], r0, rtol=1e-6, atol=1e-6)


def test_ridge_shrinks_towards_constant():
    gen = torch.Generator().manual_seed(1)
    z = torch.randn(1, 4, 2, generator=gen, dtype=f64)
    y = torch.randn(1, 4, generator=gen, dtype=f64)
    big_r, r, r0 = fit_quadratic(z, y, ridge=1e8)
    assert float(big_r.abs().max()) < 1e-6 and float(r.abs().max()) < 1e-6
    torch.testing.assert_close(r0, y.mean(-1), rtol=1e-5, atol=1e-6)


def test_dual_gradient_is_the_constraint_slack():
    gen = torch.Generator().manual_seed(2)
    d, b, eps, beta = 3, 4, 0.1, 0.05
    a = torch.randn(b, d, d, generator=gen, dtype=f64)
    big_r = 0.5 * (a + a.mT)
    r = torch.randn(b, d, generator=gen, dtype=f64)
    r0 = torch.randn(b, generator=gen, dtype=f64)
    eta_min = 2 * torch.linalg.eigvalsh(big_r)[:, -1].clamp_min(0)
    eta = (eta_min + 1.5).requires_grad_(True)
    omega = torch.full((b,), 0.3, dtype=f64, requires_grad=True)
    g, kl, loss = more_dual(eta, omega, big_r, r, r0, eps, beta)
    ge, go = torch.autograd.grad(g.sum(), (eta, omega))
    torch.testing.assert_close(ge, eps - kl.detach())
    torch.testing.assert_close(go, beta - loss.detach())
    h = 1e-6
    fd = (
        more_dual(eta.detach() + h, omega.detach(), big_r, r, r0, eps, beta)[0]
        - more_dual(eta.detach() - h, omega.detach(), big_r, r, r0, eps, beta)[0]
    ) / (2 * h)
    torch.testing.assert_close(ge, fd, rtol=1e-6, atol=1e-8)


def _whitened_model(algo_before, theta, returns, ridge):
    z = whiten(theta[None], algo_before[0][None], algo_before[1][None])
    y, _, scale = standardize(returns[None])
    return fit_quadratic(z, y, ridge), scale[0, 0]


@pytest.mark.parametrize("objective", ["concave", "convex", "linear", "saddle"])
def test_dual_solution_is_optimal_and_kkt(objective):
    d, eps, beta = 2, 0.1, 0.02
    algo = MORE(torch.zeros(d), torch.eye(d), eps=eps, beta=beta, seed=4, ridge=1e-6)
    before = (algo.mean, algo.scale_tril)
    theta = algo.ask(30)
    if objective == "concave":
        returns = -(theta - 3).square().sum(-1)
    elif objective == "convex":
        returns = (theta - 0.3).square().sum(-1)
    elif objective == "linear":
        returns = theta @ torch.tensor([1.0, -2.0], dtype=f64)
    else:
        returns = theta[:, 0] ** 2 - theta[:, 1] ** 2 + theta[:, 0]
    info = algo.tell(theta, returns)
    assert int(info["fallback"]) == 0
    (big_r, r, r0), scale = _whitened_model(before, theta, returns, 1e-6)
    eta, omega = info["eta"] / scale, info["omega"] / scale
    # KKT: the KL bound is active (KL = eps up to tol); omega > 0 iff the entropy bound is active
    assert float(info["kl"]) == pytest.approx(eps, rel=1e-8)
    assert float(info["kl"]) <= eps
    if float(omega) > 0:
        assert float(info["entropy_loss"]) == pytest.approx(beta, abs=1e-12)
    else:
        assert float(info["entropy_loss"]) <= beta
    assert float(eta) > 2 * float(torch.linalg.eigvalsh(big_r[0])[-1].clamp_min(0))
    g_star = more_dual(eta[None], omega[None], big_r, r, r0, eps, beta)[0]
    for de, do in [(1.001, 0), (0.999, 0), (1, 1e-3), (1, -1e-3), (1.01, 1e-2)]:
        e = eta * de
        o = (omega + do).clamp_min(0)
        if float(e) <= 2 * float(torch.linalg.eigvalsh(big_r[0])[-1].clamp_min(0)):
            continue
        assert (
            float(more_dual(e[None], o[None], big_r, r, r0, eps, beta)[0]) >= float(g_star) - 1e-12
        )


def test_nonconcave_model_gives_a_valid_gaussian():
    algo = MORE(torch.zeros(2), torch.eye(2), eps=0.1, beta=0.05, seed=0)
    for _ in range(10):
        theta = algo.ask(12)
        info = algo.tell(theta, theta.square().sum(-1))  # convex: R positive definite
        assert not bool(info["concave"])
        assert float(info["kl"]) <= 0.1 + 1e-12
        assert float(info["entropy_loss"]) <= 0.05 + 1e-12
        assert bool((torch.linalg.eigvalsh(algo.cov) > 0).all())


def test_constant_returns_keep_q():
    algo = MORE(torch.ones(3), 2 * torch.eye(3), seed=0)
    theta = algo.ask(5)
    info = algo.tell(theta, torch.full((5,), 7.0))
    torch.testing.assert_close(algo.mean, torch.ones(3, dtype=f64), atol=1e-9, rtol=0)
    torch.testing.assert_close(algo.cov, 2 * torch.eye(3, dtype=f64), atol=1e-8, rtol=0)
    assert float(info["kl"]) < 1e-12


OBJECTIVES = ["quadratic", "linear", "noise", "heavy", "bumpy", "ties"]


@given(
    seed=st.integers(0, 2**31 - 1),
    d=st.integers(2, 10),
    k=st.integers(3, 27),
    log_cond=st.floats(0.0, 14.0),
    log_scale=st.floats(-4.0, 4.0),
    eps=st.floats(0.01, 1.0),
    beta_frac=st.floats(0.0, 2.0),
    ridge=st.sampled_from([1e-8, 1e-4, 1.0]),
    kind=st.sampled_from(OBJECTIVES),
)
@settings(max_examples=60, deadline=None)
def test_bounds_always_hold(seed, d, k, log_cond, log_scale, eps, beta_frac, ridge, kind):
    gen = torch.Generator().manual_seed(seed)
    beta = beta_frac * eps
    mean = 10**log_scale * torch.randn(2, d, generator=gen, dtype=f64)
    cov = 10 ** (2 * log_scale) * torch.stack([random_spd(gen, d, log_cond) for _ in range(2)])
    algo = MORE(mean, cov, eps=eps, beta=beta, seed=seed, ridge=ridge)
    for _ in range(3):
        theta = algo.ask(k)
        info = algo.tell(theta, sample_returns(kind, theta / 10**log_scale, gen))
        assert bool((info["kl"] <= eps + 1e-4).all()), info["kl"]
        assert bool((info["entropy_loss"] <= beta + 1e-6).all()), info["entropy_loss"]
        assert bool(torch.isfinite(algo.mean).all()) and bool(torch.isfinite(algo.cov).all())


def test_infinite_beta_is_kl_only():
    algo = MORE(torch.zeros(2), torch.eye(2), eps=0.1, beta=math.inf, seed=0)
    theta = algo.ask(20)
    info = algo.tell(theta, -(theta - 1).square().sum(-1))
    assert float(info["omega"]) == 0.0
    assert float(info["kl"]) == pytest.approx(0.1, rel=1e-8)


def test_fit_survives_samples_quantised_below_the_means_resolution():
    """A search distribution far below its mean's resolution gives samples that are the mean or
    one ulp away (whitened coordinates of 1e7 and more; this row is from CAS-MORE on BBOB at
    d = 2): the normal equations are then numerically singular, and the fit falls back to least
    squares instead of raising."""
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(3, 6, 2, generator=gen, dtype=torch.float64)
    z[1] = 0.0
    z[1, 0] = torch.tensor([-1.2957615013291747, 74050602.55493549], dtype=torch.float64)
    y = torch.randn(3, 6, generator=gen, dtype=torch.float64)
    y[1] = 0.0
    phi = quadratic_features(z[1])
    pen = torch.tensor([0.0, 1, 1, 1, 1, 1], dtype=torch.float64)
    _, info = torch.linalg.solve_ex(phi.mT @ phi / 6 + 0.1 * torch.diag(pen), phi.mT @ y[1] / 6)
    assert int(info) != 0  # what the plain solve meets
    big_r, r, r0 = fit_quadratic(z, y, ridge=0.1)
    assert all(bool(torch.isfinite(t).all()) for t in (big_r, r, r0))
    assert float(big_r[1].abs().max()) == 0 and float(r[1].abs().max()) == 0  # y = 0: no model
    want = fit_quadratic(z[[0, 2]], y[[0, 2]], ridge=0.1)
    for got, w in zip((big_r, r, r0), want, strict=True):
        torch.testing.assert_close(got[[0, 2]], w)
