"""The categorical trust region (the I-projection of a soft-max onto a KL ball and an entropy
bound): both bounds hold, measured independently with ``torch.distributions`` in float64; the
exact variant lands on the active bounds; identity where feasible; optimality among feasible
distributions; the KKT form; products of categoricals; first and second derivatives; extremes;
empty batches; vmap and torch.compile; bad input."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.distributions import Categorical, kl_divergence

from projection_layers import SoftmaxEntropyKLProjection
from projection_layers import functional as PF
from projection_layers.softmax_kl import _Multipliers
from projection_layers.validation import rounding_slack

dtypes = st.sampled_from([torch.float32, torch.float64])


def _parts(t, sizes):
    return torch.split(t.double(), list(sizes), -1) if sizes else (t.double(),)


def _measured(log_p, q_log_probs, sizes=None):
    """KL(p || q) and H(p), totals over factors, by torch.distributions in float64.

    ``kl_divergence`` returns inf wherever q's probability underflows to 0 (log q of -1e4),
    even where p's is 0 too or tiny; there the KL is its sum over p's log-probabilities, which
    torch.distributions normalises as well."""
    kl = h = 0.0
    for lp, lq in zip(_parts(log_p, sizes), _parts(q_log_probs, sizes), strict=True):
        p, q = Categorical(logits=lp), Categorical(logits=lq)
        by_torch = kl_divergence(p, q)
        by_logits = (p.probs * (p.logits - q.logits)).sum(-1)
        kl = kl + torch.where(torch.isfinite(by_torch), by_torch, by_logits)
        h = h + p.entropy()
    return kl, h


def _case(logits, q_log_probs, eps, beta, sizes=None, exact=True):
    """Which bounds are active per row (bit 1: KL, bit 2: entropy), decided in float64 as the
    layer's solve is."""
    logits, q_log_probs = logits.double(), q_log_probs.double()
    beta = beta.double() if isinstance(beta, torch.Tensor) else beta
    n = logits.shape[-1]
    sizes = tuple(sizes) if sizes else (n,)
    x = torch.cat([torch.log_softmax(t, -1) for t in torch.split(logits, list(sizes), -1)], -1)
    y = torch.cat([torch.log_softmax(t, -1) for t in torch.split(q_log_probs, list(sizes), -1)], -1)
    batch = x.shape[:-1]
    e = torch.as_tensor(eps, dtype=x.dtype).expand(batch)
    b = torch.as_tensor(-math.inf if beta is None else beta, dtype=x.dtype).expand(batch)
    return _Multipliers.apply(x, y, e, b, sizes, exact)[2]


def _inputs(seed, batch, n, scale, q_scale, dtype):
    gen = torch.Generator().manual_seed(seed)
    logits = torch.randn(batch, n, generator=gen, dtype=torch.float64) * scale
    q = torch.log_softmax(torch.randn(batch, n, generator=gen, dtype=torch.float64) * q_scale, -1)
    return logits.to(dtype), q.to(dtype)


def _boundary_tol(dtype, kl_or_h):
    # float64: measured <= 1e-15. float32 (solved in float64): the KL of the float32 result
    # carries the rounding of its log-probabilities (up to 1e4 in size at saturated logits),
    # so the boundary holds to the slack of the feasible checks, sqrt(eps) relative
    scale = max(1.0, abs(kl_or_h))
    return 1e-12 * scale if dtype == torch.float64 else math.sqrt(torch.finfo(dtype).eps) * scale


@settings(max_examples=120, deadline=None)
@given(
    n=st.integers(2, 100),
    seed=st.integers(0, 2**31 - 1),
    scale=st.sampled_from([0.0, 0.3, 3.0, 30.0, 1e4]),
    q_scale=st.sampled_from([0.0, 0.5, 3.0, 30.0]),
    eps=st.sampled_from([1e-4, 1e-3, 0.03, 0.3, 1.0, 10.0]),
    frac=st.one_of(st.none(), st.floats(0.0, 1.0)),
    exact=st.booleans(),
    dtype=dtypes,
)
def test_both_bounds_hold_and_exact_lands_on_the_active_ones(
    n, seed, scale, q_scale, eps, frac, exact, dtype
):
    logits, q = _inputs(seed, 12, n, scale, q_scale, dtype)
    h_q = PF.softmax_entropy(q.double())
    # the bound is a share of each row's H(q) (as H(q) >= beta is required), one per state
    beta = None if frac is None else (frac * h_q).to(dtype)
    proj = SoftmaxEntropyKLProjection(eps, exact=exact)
    out = proj(logits, q, min_entropy=beta)
    assert out.dtype == dtype and out.shape == logits.shape and torch.isfinite(out).all()
    kl, h = _measured(out, q)
    # the slack of the output's dtype, as its feasible check allows
    assert (kl <= eps + rounding_slack(out, eps, None)).all()
    if beta is not None:
        b = beta.double()
        assert (h >= b - rounding_slack(out, b, None)).all()
    assert proj.feasible(out, q, min_entropy=beta).all()
    case = _case(logits, q, eps, beta, exact=exact)
    on_kl = (case == 1) | (case == 3)
    if exact:
        assert ((kl - eps)[on_kl].abs() <= _boundary_tol(dtype, eps)).all()
    else:  # inside the KL ball by at most the documented relative slack (or the rounding)
        low = eps * math.exp(-1e-3) - _boundary_tol(dtype, eps)
        assert (kl[on_kl] >= low).all()
    if beta is not None:
        b = beta.double()
        assert ((h - b)[case >= 2].abs() <= _boundary_tol(dtype, float(b.abs().max()))).all()
    # where both bounds hold, the input's log-probabilities are returned
    torch.testing.assert_close(out[case == 0], torch.log_softmax(logits, -1)[case == 0])


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(2, 30),
    seed=st.integers(0, 2**31 - 1),
    eps=st.sampled_from([1e-3, 0.05, 0.5]),
    frac=st.floats(0.5, 1.0),
    dtype=dtypes,
)
def test_feasible_is_never_true_on_an_infeasible_distribution(n, seed, eps, frac, dtype):
    logits, q = _inputs(seed, 32, n, 3.0, 1.0, dtype)
    beta = (frac * PF.softmax_entropy(q.double())).to(dtype)
    proj = SoftmaxEntropyKLProjection(eps, exact=True)
    kl, h = _measured(logits, q)
    raw_ok = proj.feasible(logits, q, min_entropy=beta)
    b = beta.double()
    # violated by more than the slack of the inputs' dtype (with 1% to spare for the rounding
    # of feasible's own float32 sums)
    infeasible = (kl > eps + 1.01 * rounding_slack(logits, eps, None)) | (
        h < b - 1.01 * rounding_slack(logits, b, None)
    )
    assert not raw_ok[infeasible].any()
    assert proj.feasible(proj(logits, q, min_entropy=beta), q, min_entropy=beta).all()


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(2, 8),
    seed=st.integers(0, 2**31 - 1),
    eps=st.sampled_from([0.01, 0.1, 0.5]),
    frac=st.floats(0.6, 1.0),
)
def test_is_the_i_projection_among_feasible_distributions(n, seed, eps, frac):
    logits, q = _inputs(seed, 32, n, 3.0, 0.7, torch.float64)
    beta = frac * PF.softmax_entropy(q)
    log_r = torch.log_softmax(logits, -1)
    best = PF.softmax_entropy_kl_projection(logits, q, eps, beta, exact=True)

    def kl_to_r(log_p):
        return (log_p.exp() * (log_p - log_r)).sum(-1)

    # other feasible distributions: q itself, projections of random logits, and mixtures of
    # the result with them (the feasible set is convex)
    gen = torch.Generator().manual_seed(seed)
    others = [q]
    for _ in range(4):
        z = torch.randn(logits.shape, generator=gen, dtype=torch.float64) * 4
        others.append(PF.softmax_entropy_kl_projection(z, q, eps, beta, exact=True))
    for lam in (0.1, 0.5):
        others += [torch.log((1 - lam) * best.exp() + lam * o.exp()) for o in others[:3]]
    for other in others:
        kl, h = _measured(other, q)
        feasible = (kl <= eps + 1e-12) & (h >= beta - 1e-12)
        assert (kl_to_r(best)[feasible] <= kl_to_r(other)[feasible] + 1e-10).all()


def test_kkt_form_and_cases():
    """p is proportional to r^a q^b with a, b >= 0 and a + b <= 1; b > 0 only on the KL bound,
    a + b < 1 only on the entropy bound; all four cases occur."""
    logits, q = _inputs(5, 400, 6, 3.0, 0.5, torch.float64)
    beta = 0.9 * PF.softmax_entropy(q)
    eps = 0.3
    out = PF.softmax_entropy_kl_projection(logits, q, eps, beta, exact=True)
    case = _case(logits, q, eps, beta)
    assert {int(k) for k in case.unique()} == {0, 1, 2, 3}
    log_r = torch.log_softmax(logits, -1)
    # regress log p on (log r, log q, 1) per row: the fit is exact
    design = torch.stack([log_r, q, torch.ones_like(q)], -1)
    coef = torch.linalg.lstsq(design, out.unsqueeze(-1)).solution.squeeze(-1)
    a, b = coef[..., 0], coef[..., 1]
    torch.testing.assert_close(design @ coef.unsqueeze(-1), out.unsqueeze(-1))
    assert (a > 0).all() and (b >= -1e-9).all() and (a + b <= 1 + 1e-9).all()
    kl, h = _measured(out, q)
    assert ((b > 1e-6) <= ((kl - eps).abs() < 1e-9)).all()
    assert ((a + b < 1 - 1e-6) <= ((h - beta).abs() < 1e-9)).all()
    assert ((case == 3) >= ((b > 1e-6) & (a + b < 1 - 1e-6))).all()


@pytest.mark.parametrize("sizes", [(3, 4), (2, 2, 2), (5, 1, 3)])
def test_products_of_categoricals_bound_the_totals(sizes):
    n = sum(sizes)
    logits, q_raw = _inputs(1, 200, n, 4.0, 0.5, torch.float64)
    q = torch.cat([torch.log_softmax(t, -1) for t in torch.split(q_raw, list(sizes), -1)], -1)
    h_q = sum(PF.softmax_entropy(t) for t in torch.split(q, list(sizes), -1))
    beta, eps = 0.9 * h_q, 0.2
    proj = SoftmaxEntropyKLProjection(eps, sizes=sizes, exact=True)
    out = proj(logits, q, min_entropy=beta)
    for part in torch.split(out, list(sizes), -1):  # each factor is normalised
        torch.testing.assert_close(part.exp().sum(-1), torch.ones(200, dtype=torch.float64))
    kl, h = _measured(out, q, sizes)
    case = _case(logits, q, eps, beta, sizes)
    assert {int(k) for k in case.unique()} >= {1, 2, 3}
    assert (kl <= eps + 1e-12).all() and (h >= beta - 1e-12).all()
    assert ((kl - eps)[(case == 1) | (case == 3)].abs() <= 1e-12).all()
    assert ((h - beta)[case >= 2].abs() <= 1e-12).all()
    assert proj.feasible(out, q, min_entropy=beta).all()
    # one shared (a, b) for all factors: log p_g = a log r_g + b log q_g - log Z_g, fitted per
    # factor of at least 3 categories (3 unknowns per row)
    fits = []
    for z_g, q_g, p_g in zip(*(torch.split(t, list(sizes), -1) for t in (logits, q, out))):
        if z_g.shape[-1] >= 3:
            design = torch.stack([torch.log_softmax(z_g, -1), q_g, torch.ones_like(q_g)], -1)
            fits.append(torch.linalg.lstsq(design, p_g.unsqueeze(-1)).solution[:, :2, 0])
    for other in fits[1:]:
        torch.testing.assert_close(other, fits[0])


@pytest.mark.parametrize("exact", [False, True])
def test_gradient_ascent_through_the_layer_stays_in_the_trust_region(exact):
    """A PPO-like update: maximise the expected advantage of the projected policy by Adam on the
    raw logits, starting at q; after every step both bounds hold, the objective rises, and the
    KL bound ends up binding in every state (the trust region is what limits the step)."""
    gen = torch.Generator().manual_seed(12)
    q = torch.log_softmax(torch.randn(32, 5, generator=gen, dtype=torch.float64), -1)
    advantage = torch.randn(32, 5, generator=gen, dtype=torch.float64)
    beta = 0.8 * PF.softmax_entropy(q)
    proj = SoftmaxEntropyKLProjection(0.05, exact=exact)
    logits = q.clone().requires_grad_()
    opt = torch.optim.Adam([logits], lr=0.1)
    values = []
    for _ in range(60):
        out = proj(logits, q, min_entropy=beta)
        value = (out.exp() * advantage).sum()
        values.append(value.item())
        opt.zero_grad()
        (-value).backward()
        opt.step()
        with torch.no_grad():
            after = proj(logits, q, min_entropy=beta)
            assert proj.feasible(after, q, min_entropy=beta).all()
    assert values[-1] > values[0] + 1.0
    kl, _ = _measured(after, q)
    assert (kl > 0.05 * 0.99).all()


def test_bernoulli_factors_as_pairs():
    gen = torch.Generator().manual_seed(4)
    bits = torch.randn(50, 4, generator=gen, dtype=torch.float64) * 5
    q_bits = torch.randn(50, 4, generator=gen, dtype=torch.float64)

    def pairs(x):
        return torch.stack([torch.zeros_like(x), x], -1).flatten(-2)

    q = pairs(q_bits)
    beta = 0.8 * PF.bernoulli_entropy(q_bits)
    out = PF.softmax_entropy_kl_projection(pairs(bits), q, 0.1, beta, sizes=(2,) * 4)
    p = out.unflatten(-1, (4, 2)).exp()[..., 1]
    kl, h = _measured(out, q, (2,) * 4)
    assert (kl <= 0.1 + 1e-8).all() and (h >= beta - 1e-8).all()
    torch.testing.assert_close(h, PF.bernoulli_entropy(torch.logit(p)))


def test_gradcheck_and_gradgradcheck_float64():
    gen = torch.Generator().manual_seed(2)
    logits = (torch.randn(8, 5, generator=gen, dtype=torch.float64) * 2).requires_grad_()
    q = torch.log_softmax(torch.randn(8, 5, generator=gen, dtype=torch.float64) * 0.5, -1)
    q.requires_grad_()
    h_q = PF.softmax_entropy(q.detach())
    seen = set()
    for eps, frac in [(0.05, None), (0.3, 0.9), (0.02, 0.97), (1.0, 0.99), (2.0, 0.7)]:
        beta = None if frac is None else frac * h_q
        seen |= {int(k) for k in _case(logits.detach(), q.detach(), eps, beta).unique()}

        def fn(z, lq, eps=eps, beta=beta):
            return PF.softmax_entropy_kl_projection(z, lq, eps, beta, exact=True)

        assert torch.autograd.gradcheck(fn, (logits, q))
        assert torch.autograd.gradgradcheck(fn, (logits, q))
    assert seen == {0, 1, 2, 3}
    # the bounds as inputs
    eps_t = torch.tensor([0.05, 0.1, 0.3, 0.3, 0.02, 0.5, 0.2, 0.1], dtype=torch.float64)
    beta_t = 0.95 * h_q
    eps_t.requires_grad_()
    beta_t.requires_grad_()

    def with_bounds(z, lq, e, b):
        return PF.softmax_entropy_kl_projection(z, lq, e, b, exact=True)

    assert torch.autograd.gradcheck(with_bounds, (logits, q, eps_t, beta_t))
    assert torch.autograd.gradgradcheck(with_bounds, (logits, q, eps_t, beta_t))
    product = (torch.randn(6, 7, generator=gen, dtype=torch.float64) * 2).requires_grad_()
    q_prod = torch.cat(
        [torch.log_softmax(torch.randn(6, k, generator=gen), -1) for k in (3, 4)], -1
    )
    q_prod = q_prod.double()

    beta_prod = 0.95 * PF.softmax_entropy(q_prod, (3, 4))

    def multi(z):
        return PF.softmax_entropy_kl_projection(z, q_prod, 0.1, beta_prod, (3, 4), exact=True)

    assert torch.autograd.gradcheck(multi, (product,))
    assert torch.autograd.gradgradcheck(multi, (product,))


def test_inexact_is_close_to_exact_and_differentiable():
    """exact=False lands inside the KL ball by at most the documented relative slack, so its
    result is close to the exact one; its gradients (those of the boundary solution, evaluated
    at its own point) are finite and close to the exact variant's."""
    gen = torch.Generator().manual_seed(3)
    logits = (torch.randn(6, 4, generator=gen, dtype=torch.float64) * 2).requires_grad_()
    q = torch.log_softmax(torch.randn(6, 4, generator=gen, dtype=torch.float64), -1)
    out = PF.softmax_entropy_kl_projection(logits, q, 0.05, None)
    exact = PF.softmax_entropy_kl_projection(logits, q, 0.05, None, exact=True)
    assert (_case(logits.detach(), q, 0.05, None) == 1).all()
    torch.testing.assert_close(out, exact, atol=1e-3, rtol=0)
    (g,) = torch.autograd.grad(out[:, 0].sum(), logits)
    (g_exact,) = torch.autograd.grad(exact[:, 0].sum(), logits)
    assert torch.isfinite(g).all()
    torch.testing.assert_close(g, g_exact, atol=1e-2, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_extreme_inputs_give_finite_values_and_derivatives(dtype):
    rows = [[1e4, -1e4, 0.0, 3.0], [-1e4, -1e4, -1e4, 1e4], [0.0, 0.0, 0.0, 1e-3], [2.0, 1, 0, -1]]
    logits = torch.tensor(rows, dtype=dtype).repeat(3, 1).requires_grad_()
    q_rows = [[0.0, 0.0, 0.0, 0.0], [-1e4, 0.0, -30.0, -1e4], [5.0, 0.0, 0.0, -5.0]]
    q = torch.log_softmax(torch.tensor(q_rows, dtype=dtype).repeat_interleave(4, 0), -1)
    h_q = PF.softmax_entropy(q.double())
    for eps in (1e-4, 0.1, 10.0):
        for frac in (None, 0.0, 0.5, 1.0):
            beta = None if frac is None else (frac * h_q).to(dtype)
            for exact in (False, True):
                log_p = PF.softmax_entropy_kl_projection(logits, q, eps, beta, exact=exact)
                assert torch.isfinite(log_p).all()
                kl, h = _measured(log_p, q)
                assert (kl <= eps + rounding_slack(log_p, eps, None)).all()
                if beta is not None:
                    b = beta.double()
                    assert (h >= b - rounding_slack(log_p, b, None)).all()
                loss = (log_p.exp() * torch.arange(4, dtype=dtype)).sum()
                (g,) = torch.autograd.grad(loss, logits, create_graph=True)
                (gg,) = torch.autograd.grad(g.square().sum(), logits)
                assert torch.isfinite(g).all() and torch.isfinite(gg).all()


def test_many_categories():
    logits, q = _inputs(7, 16, 100, 30.0, 1.0, torch.float64)
    beta = 0.95 * PF.softmax_entropy(q)
    out = PF.softmax_entropy_kl_projection(logits, q, 0.05, beta, exact=True)
    kl, h = _measured(out, q)
    assert (kl - 0.05).abs().max() <= 1e-12 and (h >= beta - 1e-12).all()


def test_empty_batches_and_broadcasting():
    proj = SoftmaxEntropyKLProjection(0.1, min_entropy=0.5)
    empty = torch.zeros(0, 5)
    assert proj(empty, torch.zeros(0, 5)).shape == (0, 5)
    assert proj.feasible(empty, torch.zeros(0, 5)).shape == (0,)
    logits, q = _inputs(8, 6, 5, 3.0, 0.3, torch.float64)
    # one q for every row, and one bound per row
    eps = torch.linspace(0.01, 0.5, 6, dtype=torch.float64)
    out = proj(logits, q[0], eps=eps)
    for i in range(6):
        torch.testing.assert_close(out[i], proj(logits[i], q[0], eps=float(eps[i])))


def test_identity_where_feasible_returns_the_inputs_log_probabilities():
    logits, q = _inputs(9, 8, 5, 0.3, 0.3, torch.float64)
    out = PF.softmax_entropy_kl_projection(logits, q, 10.0, 0.0)
    assert torch.equal(out, torch.log_softmax(logits, -1))
    # at the start of an update r = q: the layer maps q to itself
    assert torch.equal(PF.softmax_entropy_kl_projection(q, q, 1e-4, 0.9), torch.log_softmax(q, -1))


def test_vmap_matches_the_batch():
    proj = SoftmaxEntropyKLProjection(0.1, min_entropy=1.2, exact=True)
    logits, q = _inputs(10, 12, 5, 3.0, 0.3, torch.float64)
    torch.testing.assert_close(torch.func.vmap(proj)(logits, q), proj(logits, q))
    (g,) = torch.autograd.grad(proj(logits.requires_grad_(), q)[:, 0].sum(), logits)
    g_vmap = torch.func.vmap(torch.func.grad(lambda z, lq: proj(z, lq)[0]))(logits, q)
    torch.testing.assert_close(g_vmap, g)


@pytest.mark.slow  # the nested solve unrolls into a large graph: ~200 s to compile on 2 cores
def test_compiles_with_fullgraph_and_matches_eager():
    exact = True
    proj = SoftmaxEntropyKLProjection(0.3, exact=exact)
    logits, q = _inputs(5, 64, 6, 3.0, 0.5, torch.float64)
    logits[:4] = q[:4]  # rows where the projection is the identity
    beta = 0.9 * PF.softmax_entropy(q)
    assert {int(k) for k in _case(logits, q, 0.3, beta, exact=exact).unique()} == {0, 1, 2, 3}
    torch.compiler.reset()
    compiled = torch.compile(proj, fullgraph=True, backend="aot_eager")
    weights = torch.randn(64, 6, generator=torch.Generator().manual_seed(2), dtype=torch.float64)

    def run(layer):
        z = logits.clone().requires_grad_()
        lq = q.clone().requires_grad_()
        out = layer(z, lq, min_entropy=beta)
        return [out.detach(), *torch.autograd.grad((out * weights).sum(), [z, lq])]

    for got, want in zip(run(compiled), run(proj), strict=True):
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)


def test_bad_arguments_name_the_parameter():
    z = torch.randn(3, 4)
    q = torch.log_softmax(torch.randn(3, 4), -1)
    with pytest.raises(ValueError, match="eps"):
        SoftmaxEntropyKLProjection(0.0)
    with pytest.raises(ValueError, match="eps"):
        PF.softmax_entropy_kl_projection(z, q, -1.0)
    with pytest.raises(ValueError, match="min_entropy must be <= log"):
        PF.softmax_entropy_kl_projection(z, q, 0.1, 2.0)
    with pytest.raises(ValueError, match="min_entropy.*q_log_probs"):
        PF.softmax_entropy_kl_projection(z, torch.tensor([0.0, -50.0, -50.0, -50.0]), 0.1, 1.0)
    with pytest.raises(ValueError, match="sizes"):
        PF.softmax_entropy_kl_projection(z, q, 0.1, sizes=(2, 3))
    with pytest.raises(ValueError, match="last dimension"):
        PF.softmax_entropy_kl_projection(z, q[:, :3], 0.1)
    masked = z.clone()
    masked[0, 1] = -math.inf
    with pytest.raises(ValueError, match="logits must be finite"):
        PF.softmax_entropy_kl_projection(masked, q, 0.1)
    with pytest.raises(ValueError, match="q_log_probs must be finite"):
        PF.softmax_entropy_kl_projection(z, masked, 0.1)
    with pytest.raises(ValueError, match="min_entropy must be finite"):
        SoftmaxEntropyKLProjection(0.1, min_entropy=math.nan)
    assert "eps=0.1, min_entropy=0.5, exact=True" in repr(
        SoftmaxEntropyKLProjection(0.1, 0.5, exact=True)
    )
