"""The tempered soft-max projection (the KL projection onto an entropy bound): the bound holds
and lands on the boundary, identity where feasible, scale invariance, optimality among feasible
distributions, products of categoricals and Bernoulli factors, derivatives, extremes, vmap."""

import math

import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from projection_layers import BernoulliEntropyProjection, SoftmaxEntropyProjection
from projection_layers import functional as PF

dtypes = st.sampled_from([torch.float32, torch.float64])


def _tol(dtype, bound):
    # float64: measured <= 3e-14; float32: the rounding of a float32 entropy (measured <= 4e-6)
    return (1e-12 if dtype == torch.float64 else 1e-5) * max(1.0, abs(bound))


def _entropy(log_p, sizes=None):
    return PF.softmax_entropy(log_p.double(), sizes)


@settings(max_examples=150, deadline=None)
@given(
    n=st.integers(1, 200),
    seed=st.integers(0, 2**31 - 1),
    scale=st.sampled_from([0.0, 0.1, 1.0, 10.0, 1e4]),
    frac=st.floats(-0.5, 1.0),
    dtype=dtypes,
)
@example(n=91, seed=866, scale=1e4, frac=0.1484375, dtype=torch.float64)  # needed 16 steps
def test_lands_on_the_bound_where_active_and_is_the_identity_elsewhere(n, seed, scale, frac, dtype):
    gen = torch.Generator().manual_seed(seed)
    logits = (torch.randn(16, n, generator=gen, dtype=torch.float64) * scale).to(dtype)
    beta = frac * math.log(n)
    log_p = PF.softmax_entropy_projection(logits, beta, method="tempered")
    assert log_p.dtype == dtype and torch.isfinite(log_p).all()
    entropy = _entropy(log_p)
    tol = _tol(dtype, beta)
    assert (entropy >= beta - tol).all()
    active = PF.softmax_entropy(logits) < beta
    if dtype == torch.float64 or scale <= 10.0:
        assert ((entropy - beta)[active].abs() <= tol).all()
    # float32 with logits of 1e4: the rounding of F can stall the root a little inside the bound
    # (documented at TEMPERED_NEWTON_STEPS); the bound itself holds, as asserted above
    torch.testing.assert_close(log_p[~active], torch.log_softmax(logits, -1)[~active])


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 30), seed=st.integers(0, 2**31 - 1), c=st.floats(1.5, 50.0))
def test_invariant_to_the_logits_scale_where_active(n, seed, c):
    # softmax(s z) on the bound depends on z only through its direction: scaling the logits
    # scales s by 1 / c (the mixture of Sec. 6 has no such property)
    gen = torch.Generator().manual_seed(seed)
    logits = torch.randn(8, n, generator=gen, dtype=torch.float64) * 3
    beta = 0.9 * math.log(n)
    a = PF.softmax_entropy_projection(logits, beta, method="tempered")
    b = PF.softmax_entropy_projection(c * logits, beta, method="tempered")
    active = PF.softmax_entropy(logits) < beta  # then also for c > 1
    torch.testing.assert_close(a[active], b[active], rtol=1e-9, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 12), seed=st.integers(0, 2**31 - 1), frac=st.floats(0.05, 0.95))
def test_is_the_kl_projection_among_feasible_distributions(n, seed, frac):
    gen = torch.Generator().manual_seed(seed)
    logits = torch.randn(32, n, generator=gen, dtype=torch.float64) * 4
    beta = frac * math.log(n)
    log_r = torch.log_softmax(logits, -1)
    best = PF.softmax_entropy_projection(logits, beta, method="tempered")

    def kl(log_p):
        return (log_p.exp() * (log_p - log_r)).sum(-1)

    # every other feasible distribution is at least as far from r: the paper's mixture, its exact
    # variant, and random feasible ones (random logits projected onto the bound)
    others = [
        PF.softmax_entropy_projection(logits, beta, method="mixture"),
        PF.softmax_entropy_projection(logits, beta, exact=True, method="mixture"),
        PF.softmax_entropy_projection(
            torch.randn_like(logits) * 3, beta, exact=True, method="mixture"
        ),
    ]
    for other in others:
        assert (kl(best) <= kl(other) + 1e-10).all()


@pytest.mark.parametrize("sizes", [(3, 4), (2, 2, 2), (5, 1, 3)])
def test_products_of_categoricals_share_one_temperature(sizes):
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(10, sum(sizes), generator=gen, dtype=torch.float64) * 5
    beta = 0.8 * sum(math.log(k) for k in sizes)
    log_p = PF.softmax_entropy_projection(logits, beta, method="tempered", sizes=sizes)
    parts = torch.split(log_p, list(sizes), -1)
    for part in parts:  # each factor is normalised
        torch.testing.assert_close(part.exp().sum(-1), torch.ones(10, dtype=torch.float64))
    total = _entropy(log_p, sizes)
    active = PF.softmax_entropy(logits, sizes) < beta
    assert active.any()
    assert ((total - beta)[active].abs() <= 1e-12).all()
    s = PF.tempered_temperature(logits, beta, sizes)
    for part, z in zip(parts, torch.split(logits, list(sizes), -1), strict=True):
        torch.testing.assert_close(part, torch.log_softmax(s.unsqueeze(-1) * z, -1))


def test_bernoulli_factors():
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(10, 4, generator=gen, dtype=torch.float64) * 6
    beta = 0.7 * 4 * math.log(2)
    proj = BernoulliEntropyProjection(beta)
    out = proj(x)
    entropy = PF.bernoulli_entropy(out)
    active = PF.bernoulli_entropy(x) < beta
    assert active.any() and proj.feasible(out).all()
    assert ((entropy - beta)[active].abs() <= 1e-12).all()
    torch.testing.assert_close(out[~active], x[~active])
    # the same as the two-category soft-max of (0, x) per bit
    pairs = torch.stack([torch.zeros_like(x), x], -1).flatten(-2)
    log_p = PF.softmax_entropy_projection(pairs, beta, method="tempered", sizes=(2,) * 4)
    torch.testing.assert_close(log_p.unflatten(-1, (4, 2)).softmax(-1)[..., 1], out.sigmoid())


def test_gradcheck_and_gradgradcheck_float64():
    gen = torch.Generator().manual_seed(2)
    logits = (torch.randn(5, 6, generator=gen, dtype=torch.float64) * 3).requires_grad_(True)
    for beta in (0.3, 1.2, 1.7):  # mixed active / inactive rows, then all active
        torch.autograd.gradcheck(
            lambda z, b=beta: PF.softmax_entropy_projection(z, b, method="tempered"), (logits,)
        )
        torch.autograd.gradgradcheck(
            lambda z, b=beta: PF.softmax_entropy_projection(z, b, method="tempered"), (logits,)
        )
    beta = torch.tensor([0.3, 1.0, 1.5, 1.7, 1.79], dtype=torch.float64, requires_grad=True)

    def with_bound(z, b):
        return PF.softmax_entropy_projection(z, b, method="tempered")

    assert torch.autograd.gradcheck(with_bound, (logits, beta))
    assert torch.autograd.gradgradcheck(with_bound, (logits, beta))
    product = (torch.randn(4, 7, generator=gen, dtype=torch.float64) * 2).requires_grad_(True)

    def multi(z):
        return PF.softmax_entropy_projection(z, 2.0, method="tempered", sizes=(3, 4))

    assert torch.autograd.gradcheck(multi, (product,))
    assert torch.autograd.gradgradcheck(multi, (product,))
    bits = (torch.randn(4, 3, generator=gen, dtype=torch.float64) * 4).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: PF.tempered_bernoulli_projection(x, 1.5), (bits,))
    assert torch.autograd.gradgradcheck(lambda x: PF.tempered_bernoulli_projection(x, 1.5), (bits,))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_extreme_logits_give_finite_values_and_derivatives(dtype):
    rows = [[1e4, -1e4, 0.0, 3.0], [-1e4, -1e4, -1e4, 1e4], [0.0, 0.0, 0.0, 1e-3], [2.0, 1, 0, -1]]
    logits = torch.tensor(rows, dtype=dtype, requires_grad=True)
    for beta in (0.0, 0.5, math.log(4) - 1e-6, math.log(4)):
        log_p = PF.softmax_entropy_projection(logits, beta, method="tempered")
        assert torch.isfinite(log_p).all()
        assert (_entropy(log_p) >= beta - _tol(dtype, beta)).all()
        loss = (log_p.exp() * torch.arange(4, dtype=dtype)).sum()
        (g,) = torch.autograd.grad(loss, logits, create_graph=True)
        (gg,) = torch.autograd.grad(g.square().sum(), logits)
        assert torch.isfinite(g).all() and torch.isfinite(gg).all()


def test_many_categories():
    logits = torch.randn(4, 1000, dtype=torch.float64) * 30
    log_p = PF.softmax_entropy_projection(logits, 6.0, method="tempered")
    assert (_entropy(log_p) - 6.0).abs().max() <= 1e-12


def test_vmap_and_the_module():
    proj = SoftmaxEntropyProjection(1.0, method="tempered")
    logits = torch.randn(6, 5, dtype=torch.float64) * 4
    torch.testing.assert_close(torch.func.vmap(proj)(logits), proj(logits))
    assert proj.feasible(proj(logits)).all()
    assert "tempered" in repr(proj)


def test_bad_arguments_name_the_parameter():
    z = torch.randn(3, 4)
    with pytest.raises(ValueError, match="method"):
        SoftmaxEntropyProjection(0.5, method="softer")
    with pytest.raises(ValueError, match="exact"):
        SoftmaxEntropyProjection(0.5, method="tempered", exact=True)
    with pytest.raises(ValueError, match="sizes"):
        PF.softmax_entropy_projection(z, 0.5, method="tempered", sizes=(2, 3))
    with pytest.raises(ValueError, match="sizes with several factors"):
        PF.softmax_entropy_projection(z, 0.5, method="mixture", sizes=(2, 2))
    with pytest.raises(ValueError, match="min_entropy must be <= log"):
        PF.softmax_entropy_projection(z, 2.0, method="tempered")
    with pytest.raises(ValueError, match="min_entropy must be <= log"):
        PF.tempered_bernoulli_projection(z, 3.0)


def test_bernoulli_projected_logits_shortcut_and_temperature():
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(12, 3, generator=gen, dtype=torch.float64) * 2
    beta = 0.6 * 3 * math.log(2)
    assert PF.bernoulli_projected_logits(x, -1.0) is x  # holds in every row: the same tensor
    out = PF.bernoulli_projected_logits(x, beta)
    torch.testing.assert_close(out, PF.tempered_bernoulli_projection(x, beta))
    s = PF.bernoulli_temperature(x, beta)
    active = PF.bernoulli_entropy(x) < beta
    assert active.any() and not active.all()
    assert (s[~active] == 1).all() and ((s[active] > 0) & (s[active] < 1)).all()
    torch.testing.assert_close(out, s.unsqueeze(-1) * x)
    y = x.clone().requires_grad_()
    (g,) = torch.autograd.grad(PF.bernoulli_projected_logits(y, beta).sum(), y)
    (ref,) = torch.autograd.grad(PF.tempered_bernoulli_projection(y, beta).sum(), y)
    torch.testing.assert_close(g, ref)
    with pytest.raises(ValueError, match="min_entropy must be <= log"):
        PF.bernoulli_projected_logits(x, 3 * math.log(2) + 0.01)
    with pytest.raises(TypeError, match="float"):
        PF.bernoulli_projected_logits(x, torch.tensor(0.5))


def test_float32_root_one_rounding_step_past_the_bound_is_nudged_onto_it():
    """Found by hypothesis: the Newton steps stop one float32 rounding error on the infeasible
    side, and a nudge below the resolution of log s used to leave it there, so the solve fell
    back to its bracket's end (entropy 0.30 for a bound of 0.0217)."""
    z = torch.tensor([[-12956.2715, 15236.3164]])
    beta = math.log(2) / 32
    entropy = _entropy(PF.softmax_entropy_projection(z, beta, method="tempered"))
    assert entropy.item() >= beta - _tol(torch.float32, beta)
    assert abs(entropy.item() - beta) <= _tol(torch.float32, beta)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_two_categories_start_from_the_root_of_the_bound(dtype):
    """Two categories: every active row's root is x*(beta) / |z_1 - z_0| (the solve's start,
    accepted where F is within its tolerance); rows whose logits share a large offset, where
    s z_i rounds, fall back to the Newton steps and still satisfy the bound."""
    from projection_layers import tempered

    gen = torch.Generator().manual_seed(3)
    logits = (torch.randn(64, 2, generator=gen, dtype=torch.float64) * 3).to(dtype)
    logits[:4] += torch.tensor([[1e3], [-1e3], [3e4], [5.0]], dtype=dtype)  # offsets
    for beta in (0.05, 0.4, 0.69):
        log_p = PF.softmax_entropy_projection(logits, beta, method="tempered")
        entropy = _entropy(log_p)
        active = PF.softmax_entropy(logits) < beta
        assert active.sum() > 4
        tol = _tol(dtype, beta)
        assert (entropy >= beta - tol).all()
        # float32 with logits of 1e3-3e4 may stall a little inside (see TEMPERED_NEWTON_STEPS)
        on = active.clone()
        if dtype == torch.float32:
            on[:3] = False
        assert ((entropy - beta)[on].abs() <= tol).all()
        # the same roots as the solve without the start (in float32, where the rounding of F
        # lets both stop anywhere within its tolerance, not in those rows)
        b = torch.tensor(beta, dtype=dtype).expand(64)  # one bound: the start applies
        assert tempered._two_category_start(logits, b, (2,), active, None) is not None
        plain = tempered._temperature_root(logits, b, (2,), active, None, two_category_start=False)
        fast = tempered._temperature_root(logits, b, (2,), active, None)
        atol = 1e-5 if dtype == torch.float32 else 1e-12
        torch.testing.assert_close(fast[on], plain[on], rtol=0, atol=atol)
