"""ProjectionPS: gradient ascent on L o g (Eq. 4 through the projection of Sec. 3)."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.distributions import MultivariateNormal

from rl.search import ProjectionPS
from rl.search.base import standardize
from tests.gaussians import random_spd
from tests.rl.search.returns import sample_returns

torch.set_num_threads(1)
f64 = torch.float64


@given(
    seed=st.integers(0, 2**31 - 1),
    d=st.integers(2, 10),
    k=st.integers(3, 27),
    log_cond=st.floats(0.0, 14.0),
    log_scale=st.floats(-4.0, 4.0),
    eps=st.floats(0.01, 1.0),
    beta_frac=st.floats(0.0, 0.99),
    lr=st.sampled_from([0.01, 0.1, 1.0]),
    kind=st.sampled_from(["quadratic", "linear", "noise", "heavy", "ties"]),
)
@settings(max_examples=40, deadline=None)
def test_bounds_always_hold(seed, d, k, log_cond, log_scale, eps, beta_frac, lr, kind):
    gen = torch.Generator().manual_seed(seed)
    beta = beta_frac * eps
    mean = 10**log_scale * torch.randn(2, d, generator=gen, dtype=f64)
    cov = 10 ** (2 * log_scale) * torch.stack([random_spd(gen, d, log_cond) for _ in range(2)])
    algo = ProjectionPS(mean, cov, eps=eps, beta=beta, seed=seed, lr=lr, steps=15)
    for _ in range(2):
        theta = algo.ask(k)
        info = algo.tell(theta, sample_returns(kind, theta / 10**log_scale, gen))
        assert bool((info["kl"] <= eps + 1e-4).all()), info["kl"]
        assert bool((info["entropy_loss"] <= beta + 1e-6).all()), info["entropy_loss"]
        assert bool((info["surrogate_gain"] >= 0).all())


def test_surrogate_is_eq4_of_the_returned_distribution():
    gen = torch.Generator().manual_seed(0)
    algo = ProjectionPS(torch.zeros(3, 2), torch.eye(2).expand(3, 2, 2), seed=0, steps=30)
    q_mean, q_tril = algo.mean, algo.scale_tril
    theta = algo.ask(9)
    returns = -(theta - 1).square().sum(-1) + 0.1 * torch.randn(3, 9, generator=gen, dtype=f64)
    info = algo.tell(theta, returns)
    # an independent reference for the density ratio: torch.distributions, axis [k] first
    pi = MultivariateNormal(algo.mean, scale_tril=algo.scale_tril)
    q = MultivariateNormal(q_mean, scale_tril=q_tril)
    w = torch.exp(pi.log_prob(theta.transpose(0, 1)) - q.log_prob(theta.transpose(0, 1))).T
    y = standardize(returns)[0]
    torch.testing.assert_close(info["surrogate"], (w * y).mean(-1))
    torch.testing.assert_close(info["objective"], (w * returns).mean(-1))
    assert bool((info["surrogate_gain"] > 0).all())


def test_uses_the_kl_budget_on_a_linear_objective():
    """Sec. 5: 'nearly always returns a solution with the maximum allowed KL'."""
    b = 16
    algo = ProjectionPS(torch.zeros(b, 2), torch.eye(2).expand(b, 2, 2), eps=0.1, beta=0.05, seed=1)
    theta = algo.ask(9)
    info = algo.tell(theta, theta @ torch.tensor([1.0, 0.5], dtype=f64))
    assert float(info["kl"].max()) <= 0.1 + 1e-9
    assert float(info["kl"].min()) > 0.095


def test_invariant_to_affine_transformations_of_thesample_returns():
    gen = torch.Generator().manual_seed(2)
    theta_q = torch.randn(2, 8, 3, generator=gen, dtype=f64)
    returns = torch.randn(2, 8, generator=gen, dtype=f64)
    out = []
    for a, c in [(1.0, 0.0), (1e4, -3e5)]:
        algo = ProjectionPS(torch.zeros(2, 3), torch.eye(3).expand(2, 3, 3), seed=0, steps=40)
        algo.tell(theta_q, a * returns + c)
        out.append((algo.mean, algo.cov))
    torch.testing.assert_close(out[0][0], out[1][0])
    torch.testing.assert_close(out[0][1], out[1][1])


def test_equivariant_to_lower_triangular_affine_maps():
    """The update runs in q's whitened coordinates: theta -> M theta + c moves the result along."""
    gen = torch.Generator().manual_seed(3)
    d = 3
    m = torch.tril(torch.randn(d, d, generator=gen, dtype=f64))
    m.diagonal().copy_(torch.rand(d, generator=gen, dtype=f64) * 10 + 0.01)
    c = torch.randn(d, generator=gen, dtype=f64) * 100
    z = torch.randn(12, d, generator=gen, dtype=f64)
    returns = -(z - 0.5).square().sum(-1)
    a = ProjectionPS(torch.zeros(d), torch.eye(d), steps=40)
    a.tell(z, returns)
    b = ProjectionPS(c, m @ m.T, steps=40)
    b.tell(z @ m.T + c, returns)
    torch.testing.assert_close(b.mean, a.mean @ m.T + c, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(b.cov, m @ a.cov @ m.T, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(b.last_info["kl"], a.last_info["kl"])


@pytest.mark.parametrize("keep_best", [True, False])
def test_optimizer_options(keep_best):
    algo = ProjectionPS(
        torch.zeros(2),
        torch.eye(2),
        seed=0,
        optimizer=torch.optim.SGD,
        optimizer_kwargs={"momentum": 0.5},
        lr=0.1,
        steps=20,
        standardize_returns=False,
        keep_best=keep_best,
    )
    for _ in range(10):
        theta = algo.ask(9)
        info = algo.tell(theta, -(theta - 1).square().sum(-1))
        assert float(info["kl"]) <= 0.1 + 1e-9
    assert float((algo.mean - 1).norm()) < 1.0
    if not keep_best:
        assert int(info["best_step"]) == 20


def test_exact_option_reaches_the_kl_boundary():
    import torch

    from rl.search import ProjectionPS

    theta_star = torch.tensor([3.0, -2.0], dtype=torch.float64)
    kls = {}
    for exact in (False, True):
        algo = ProjectionPS(torch.zeros(2), torch.eye(2), eps=0.1, beta=0.05, seed=0, exact=exact)
        assert algo.projection.exact is exact
        theta = algo.ask(9)
        info = algo.tell(theta, -(theta - theta_star).square().sum(-1))
        kls[exact] = float(info["kl"])
    assert kls[True] <= 0.1 + 1e-9 and kls[False] <= 0.1 + 1e-9
