"""The Gaussian layers' precision domain: inside it every output satisfies the bound up to the
dtype's rounding slack, measured independently in float64 (torch.distributions); outside it, or
on malformed input, a ValueError names the parameter and its range; NaN in gives NaN out; empty
batches give empty results."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from projection_layers import (
    GaussianEntropyKLProjection,
    GaussianEntropyProjection,
    GaussianKLProjection,
)
from projection_layers import functional as PF
from tests.gaussians import q_in_domain, reference_kl

dtypes = st.sampled_from([torch.float32, torch.float64])
EPS, BETA = 0.1, 0.05


def _slack(dtype, eps=EPS):
    return math.sqrt(torch.finfo(dtype).eps) * max(1.0, eps)


def _layers(exact):
    return (GaussianEntropyKLProjection(EPS, BETA, exact), GaussianKLProjection(EPS, exact))


def _assert_within(layer, mean, scale, q_mean, q_scale, diagonal, dtype):
    """The float64 reference KL (and entropy loss) within the slack, and feasible agrees."""
    assert torch.isfinite(mean).all() and torch.isfinite(scale).all()
    kl, ent_loss = reference_kl(mean, scale, q_mean, q_scale, diagonal)
    assert kl.max().item() <= EPS + _slack(dtype), kl.max().item()
    if layer.beta is not None:
        assert ent_loss.max().item() <= BETA + _slack(dtype)
    assert layer.feasible(mean, scale, q_mean, q_scale).all()


@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("layer_cls", [GaussianKLProjection, GaussianEntropyKLProjection])
def test_float32_mean_far_from_zero_in_units_of_sigma_q(layer_cls, exact):
    """An ulp of q_mean = 1 is 0.12 sigma_q = 1e-6: the mean step is rounded towards q."""
    layer = (
        layer_cls(EPS, exact=exact)
        if layer_cls is GaussianKLProjection
        else layer_cls(EPS, BETA, exact)
    )
    qm, qs = torch.tensor([1.0]), torch.tensor([1e-6])
    for offset in (1.0, 1e5 * 1e-6, 1e19 * 1e-6, 1e30 * 1e-6, 3e38):
        m, s = layer(qm + offset, qs.log(), qm, qs)
        _assert_within(layer, m, s, qm, qs, True, torch.float32)


@settings(max_examples=80, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    d=st.integers(1, 12),
    dtype=dtypes,
    exact=st.booleans(),
    log_mean_ratio=st.floats(0.0, 30.0),
    log_offset=st.floats(-3.0, 30.0),
    q_log_std=st.floats(-30.0, 30.0),
    param_scale=st.sampled_from([0.0, 0.1, 1.0, 5.0]),
)
def test_diagonal_bound_holds_for_any_mean_and_scale(
    seed, d, dtype, exact, log_mean_ratio, log_offset, q_log_std, param_scale
):
    """Diagonal q: no conditioning limit; means up to 1e30 sigma_q from 0 and from q."""
    gen = torch.Generator().manual_seed(seed)
    qs = torch.exp(q_log_std + torch.randn(16, d, generator=gen, dtype=torch.float64))
    qm = torch.randn(16, d, generator=gen, dtype=torch.float64) * qs * 10.0**log_mean_ratio
    mean = qm + torch.randn(16, d, generator=gen, dtype=torch.float64) * qs * 10.0**log_offset
    lam = qs.log() + torch.randn(16, d, generator=gen, dtype=torch.float64) * param_scale
    qm, qs, mean, lam = (t.to(dtype) for t in (qm, qs, mean, lam))
    finite = torch.isfinite(qm).all() and torch.isfinite(mean).all() and (qs > 0).all()
    if not finite:  # float32 cannot hold the drawn numbers
        return
    for layer in _layers(exact):
        m, s = layer(mean, lam, qm, qs)
        _assert_within(layer, m, s, qm, qs, True, dtype)


def _conditioned_tril(gen, n, d, log_cond, dtype):
    """Cholesky factors of U diag(s^2) U^T with random orthogonal U and singular values s
    log-uniform on [1, e^log_cond] (so cond(A_q) is about e^log_cond), from a QR (no squaring)."""
    u, _ = torch.linalg.qr(torch.randn(n, d, d, generator=gen, dtype=torch.float64))
    s = torch.exp(torch.rand(n, d, generator=gen, dtype=torch.float64) * log_cond)
    r = torch.linalg.qr(torch.diag_embed(s) @ u.mT).R
    sign = torch.where(torch.diagonal(r, dim1=-2, dim2=-1) < 0, -1.0, 1.0).to(r.dtype)
    return (sign.unsqueeze(-1) * r).mT.to(dtype)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    d=st.integers(1, 8),
    dtype=dtypes,
    exact=st.booleans(),
    log10_cond=st.floats(0.0, 11.0),
    log10_mean=st.floats(-2.0, 9.0),
    offset=st.sampled_from([0.01, 1.0, 3.0, 100.0]),
    param_scale=st.sampled_from([0.0, 0.5, 2.0]),
)
def test_full_bound_holds_inside_the_domain_and_raises_outside(
    seed, d, dtype, exact, log10_cond, log10_mean, offset, param_scale
):
    gen = torch.Generator().manual_seed(seed)
    q_tril = _conditioned_tril(gen, 16, d, log10_cond * math.log(10.0), torch.float64)
    qm = torch.randn(16, d, generator=gen, dtype=torch.float64) * 10.0**log10_mean
    white = torch.randn(16, d, 1, generator=gen, dtype=torch.float64) * offset
    mean = qm + (q_tril @ white).squeeze(-1)
    tril_p = torch.randn(16, d, d, generator=gen, dtype=torch.float64) * param_scale
    tril_p = tril_p + torch.diag_embed(torch.diagonal(q_tril, dim1=-2, dim2=-1).log())
    q_tril, qm, mean, tril_p = (t.to(dtype) for t in (q_tril, qm, mean, tril_p))
    for layer in _layers(exact):
        if not q_in_domain(qm, q_tril, False):
            with pytest.raises(ValueError, match="ill-conditioned|too far"):
                layer(mean, tril_p, qm, q_tril)
            continue
        m, a = layer(mean, tril_p, qm, q_tril)
        _assert_within(layer, m, a, qm, q_tril, False, dtype)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    d=st.integers(1, 6),
    dtype=dtypes,
    full=st.booleans(),
    log10_cond=st.floats(0.0, 10.0),
    radius=st.floats(0.2, 0.6),
)
def test_feasible_never_says_true_for_an_infeasible_gaussian(
    seed, d, dtype, full, log10_cond, radius
):
    """Gaussians near the KL boundary, any conditioning: True only where the float64 reference
    KL is within the slack."""
    gen = torch.Generator().manual_seed(seed)
    n = 32
    if full:
        q = _conditioned_tril(gen, n, d, log10_cond * math.log(10.0), torch.float64)
        a = q @ (
            torch.eye(d, dtype=torch.float64)
            + 0.1 * torch.randn(n, d, d, generator=gen, dtype=torch.float64).tril()
        )
    else:
        q = torch.exp(torch.randn(n, d, generator=gen, dtype=torch.float64) * log10_cond)
        a = q * torch.exp(0.1 * torch.randn(n, d, generator=gen, dtype=torch.float64))
    qm = torch.randn(n, d, generator=gen, dtype=torch.float64)
    white = torch.randn(n, d, generator=gen, dtype=torch.float64)
    white = white / white.norm(dim=-1, keepdim=True) * radius
    mean = qm + ((q @ white.unsqueeze(-1)).squeeze(-1) if full else q * white)
    q, a, qm, mean = (t.to(dtype) for t in (q, a, qm, mean))
    if full and not bool((torch.diagonal(a, dim1=-2, dim2=-1) > 0).all()):
        return
    for layer in _layers(False):
        ok = layer.feasible(mean, a, qm, q)
        kl, ent_loss = reference_kl(mean, a, qm, q, not full)
        good = kl <= EPS + _slack(dtype)
        if layer.beta is not None:
            good = good & (ent_loss <= BETA + _slack(dtype))
        assert not (ok & ~good).any()


def _symmetric_root_and_upper_factor():
    c = torch.tensor([[2.0, 0.5, 0.3], [0.5, 1.0, 0.2], [0.3, 0.2, 1.5]])
    lam, v = torch.linalg.eigh(c)
    return c, v @ torch.diag(lam.sqrt()) @ v.T, torch.linalg.cholesky(c).T


def test_q_scale_tril_that_is_not_lower_triangular_is_refused():
    torch.manual_seed(0)
    mp, tp = torch.randn(3) * 3, torch.randn(3, 3)
    c, sym, upper = _symmetric_root_and_upper_factor()
    lower = torch.linalg.cholesky(c)
    for layer in (*_layers(False), *_layers(True)):
        for bad in (sym, upper):
            # a square root of C, not of the lower form
            assert torch.allclose(bad.T @ bad, c, atol=1e-5)
            with pytest.raises(ValueError, match="q_scale_tril must be lower-triangular"):
                layer(mp, tp, torch.zeros(3), bad)
            with pytest.raises(ValueError, match="q_scale_tril must be lower-triangular"):
                layer.inverse(torch.zeros(3), bad)
            # feasible cannot certify a KL against a factor of the wrong form
            assert not layer.feasible(torch.zeros(3), lower, torch.zeros(3), bad)
        m, a = layer(mp, tp, torch.zeros(3), lower)
        _assert_within(layer, m, a, torch.zeros(3), lower, False, torch.float32)


def test_condition_limit_and_mean_resolution_errors_name_the_limit():
    d = 3
    ill = torch.diag(torch.tensor([1.0, 1e-4, 1.0])) + torch.tril(torch.ones(d, d), -1)
    layer = GaussianEntropyKLProjection(EPS, BETA)
    with pytest.raises(ValueError, match=r"q_scale_tril is too ill-conditioned.*2\.9e\+03"):
        layer(torch.ones(d), torch.zeros(d, d), torch.zeros(d), ill)
    m, a = layer(torch.ones(d), torch.zeros(d, d), torch.zeros(d), ill.double())
    assert layer.feasible(m, a, torch.zeros(d).double(), ill.double()).all()
    # diagonal ill-conditioning costs no accuracy and is accepted
    scaled = torch.diag(torch.tensor([1e-6, 1.0, 1e6]))
    layer(torch.ones(d), torch.zeros(d, d), torch.zeros(d), scaled)
    with pytest.raises(ValueError, match=r"q_mean is too far"):
        layer(torch.ones(d), torch.zeros(d, d), torch.full((d,), 1e4), torch.eye(d))


def test_non_finite_bounds_and_unrepresentable_stds_raise():
    e = GaussianEntropyProjection(0.0)
    with pytest.raises(ValueError, match="min_entropy must be finite"):
        e(torch.zeros(2, 3), min_entropy=float("nan"))
    with pytest.raises(ValueError, match="min_entropy must be finite"):
        e(torch.zeros(2, 3), min_entropy=torch.tensor([0.0, float("inf")]))
    with pytest.raises(ValueError, match=r"lam gives log-stds .*\[-87\.34, 88\.72\]"):
        e(torch.tensor([-200.0, 0.0, 0.0]))
    std = e(torch.tensor([-200.0, 0.0, 0.0], dtype=torch.float64))  # float64 holds it
    assert torch.isfinite(std).all() and (std > 0).all()
    assert e.feasible(std).all()
    full = GaussianEntropyProjection(0.0, diagonal=False)
    with pytest.raises(ValueError, match=r"tril_param gives log-stds"):
        full(torch.diag(torch.tensor([89.0, 0.0, 0.0])))
    for layer in _layers(False):
        with pytest.raises(ValueError, match=r"tril_param gives log-stds"):
            layer(
                torch.zeros(3),
                torch.diag(torch.tensor([89.0, 0.0, 0.0])),
                torch.zeros(3),
                torch.eye(3),
            )
        m, a = layer(
            torch.zeros(3, dtype=torch.float64),
            torch.diag(torch.tensor([89.0, 0.0, 0.0], dtype=torch.float64)),
            torch.zeros(3, dtype=torch.float64),
            torch.eye(3, dtype=torch.float64),
        )
        assert layer.feasible(m, a, torch.zeros(3).double(), torch.eye(3).double()).all()


@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("full", [False, True])
def test_nan_in_gives_nan_out_without_an_exception(exact, full):
    nan = float("nan")
    d = 3
    q_mean = torch.zeros(2, d)
    q = torch.eye(d).expand(2, d, d) if full else torch.ones(2, d)
    for layer in _layers(exact):
        mean_p = torch.tensor([[nan, 0.0, 0.0], [3.0, 0.0, 0.0]])
        tril_p = torch.zeros(2, d, d) if full else torch.zeros(2, d)
        m, a = layer(mean_p, tril_p, q_mean, q)
        assert torch.isnan(m[0]).any() and torch.isfinite(m[1]).all() and torch.isfinite(a[1]).all()
        tril_p = tril_p.clone()
        tril_p[0, ..., 0] = nan
        m, a = layer(torch.zeros(2, d), tril_p, q_mean, q)
        assert torch.isnan(a[0]).any() and torch.isfinite(a[1]).all()
    e = GaussianEntropyProjection(0.0, diagonal=not full)
    out = e(torch.full((2, d, d) if full else (2, d), nan))
    assert torch.isnan(out).any()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("full", [False, True])
def test_empty_batches_give_empty_results(dtype, exact, full):
    d = 3
    q_mean = torch.zeros(0, d, dtype=dtype)
    q = torch.eye(d, dtype=dtype).expand(0, d, d) if full else torch.ones(0, d, dtype=dtype)
    tril_p = torch.zeros(0, d, d, dtype=dtype) if full else torch.zeros(0, d, dtype=dtype)
    for layer in _layers(exact):
        mean_p = torch.zeros(0, d, dtype=dtype, requires_grad=True)
        m, a = layer(mean_p, tril_p, q_mean, q)
        assert m.shape == (0, d) and a.shape == q.shape and m.dtype == dtype
        (m.sum() + a.sum()).backward()
        assert mean_p.grad.shape == (0, d)
        p_mean, p_tril = layer.inverse(q_mean, q)
        assert p_mean.shape == (0, d) and p_tril.shape == tril_p.shape
        assert layer.feasible(m, a, q_mean, q).shape == (0,)
    e = GaussianEntropyProjection(0.0, equality=exact, diagonal=not full)
    out = e(tril_p)
    assert out.shape == tril_p.shape
    assert e.feasible(out).shape == (0,)
    assert PF.entropy_kl_projection(m, tril_p, q_mean, q, EPS, BETA)[0].shape == (0, d)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("gap", [-400.0, -80.0, -23.0, 22.0, 23.0, 45.0, 80.0, 180.0, 400.0])
def test_diagonal_log_std_gaps_beyond_the_exp_range_stay_feasible(dtype, exact, gap):
    """Log-std gaps whose exp(2 gap) overflows (45 in float32): the closed form is kept."""
    qs, qm = torch.ones(2, 3, dtype=dtype), torch.zeros(2, 3, dtype=dtype)
    lam = torch.full((2, 3), gap, dtype=dtype)
    lam[1, 0] = 0.0
    mean = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=dtype)
    for layer in _layers(exact):
        m, s = layer(mean, lam, qm, qs)
        assert (s > 0).all()
        _assert_within(layer, m, s, qm, qs, True, dtype)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    d=st.integers(1, 100),
    dtype=dtypes,
    full=st.booleans(),
    equality=st.booleans(),
    lam_scale=st.sampled_from([0.1, 5.0, 20.0, 100.0]),
    bound_per_dim=st.floats(-120.0, 120.0),
)
def test_entropy_bound_holds_or_the_std_range_error_names_lam(
    seed, d, dtype, full, equality, lam_scale, bound_per_dim
):
    gen = torch.Generator().manual_seed(seed)
    lam = torch.randn(8, d, generator=gen, dtype=torch.float64) * lam_scale
    param = torch.diag_embed(lam) if full else lam
    param, c = param.to(dtype), bound_per_dim * d
    layer = GaussianEntropyProjection(c, equality=equality, diagonal=not full)
    log_std = lam + PF.entropy_shift(lam, c, equality).unsqueeze(-1)  # float64: the answer
    low, high = (math.log(torch.finfo(dtype).tiny), math.log(torch.finfo(dtype).max))
    # margin of the float64 answer against the rounding of the float32 one
    margin = 1e-3 * max(1.0, float(log_std.abs().max()))
    if float(log_std.min()) < low - margin or float(log_std.max()) > high + margin:
        with pytest.raises(ValueError, match="(lam|tril_param) gives log-stds"):
            layer(param)
        return
    if float(log_std.min()) < low + margin or float(log_std.max()) > high - margin:
        return  # at the edge of the range either outcome is right
    out = layer(param)
    diag = torch.diagonal(out, dim1=-2, dim2=-1) if full else out
    assert torch.isfinite(diag).all() and (diag > 0).all()
    entropy = PF.gaussian_entropy_diag(diag.double())
    slack = math.sqrt(torch.finfo(dtype).eps) * max(1.0, abs(c))
    assert (entropy >= c - slack).all()
    if equality:
        assert ((entropy - c).abs() <= slack).all()
    assert layer.feasible(out).all()
