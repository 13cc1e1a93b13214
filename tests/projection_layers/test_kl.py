"""The combined entropy + KL projection of Sec. 3 and the KL-only projection."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from projection_layers import GaussianEntropyKLProjection, GaussianKLProjection
from projection_layers import functional as PF
from tests.gaussians import (
    cov_condition,
    kl_tol,
    mean_condition,
    q_in_domain,
    random_tril,
    random_tril_param,
    reference_kl,
)

dtypes = st.sampled_from([torch.float32, torch.float64])


def _inputs(gen, batch, d, dtype, diagonal, mean_scale, param_scale, q_log_scale):
    q_mean = torch.randn(batch, d, generator=gen, dtype=dtype)
    mean_param = q_mean + torch.randn(batch, d, generator=gen, dtype=dtype) * mean_scale
    if diagonal:
        q_std = (torch.randn(batch, d, generator=gen, dtype=dtype) * q_log_scale).exp()
        lam = q_std.log() + torch.randn(batch, d, generator=gen, dtype=dtype) * param_scale
        return mean_param, lam, q_mean, q_std
    q_tril = random_tril(gen, (batch,), d, dtype, log_scale=q_log_scale)
    tril_param = random_tril_param(gen, (batch,), d, dtype, scale=param_scale)
    return mean_param, tril_param, q_mean, q_tril


def _check_bounds(out_mean, out_cov, q_mean, q_cov, eps, beta, diagonal, dtype):
    kl, ent_loss = reference_kl(out_mean, out_cov, q_mean, q_cov, diagonal)
    d = q_mean.shape[-1]
    cond_mean = mean_condition(torch.cat([q_mean, out_mean]), q_cov, diagonal)
    tol = kl_tol(dtype, eps, d, cond_mean, cov_condition(q_cov, diagonal))
    assert torch.isfinite(out_mean).all() and torch.isfinite(out_cov).all()
    assert kl.max() <= eps + tol, f"KL {kl.max().item()} > eps {eps}"
    if beta is not None:
        assert ent_loss.max() <= beta + tol, f"entropy loss {ent_loss.max().item()} > beta {beta}"
    return kl


@settings(max_examples=150, deadline=None)
@given(
    d=st.integers(1, 50),
    seed=st.integers(0, 2**31 - 1),
    diagonal=st.booleans(),
    dtype=dtypes,
    eps=st.floats(1e-3, 5.0),
    beta_frac=st.floats(0.0, 0.999),
    mean_scale=st.sampled_from([0.0, 0.01, 1.0, 100.0]),
    param_scale=st.sampled_from([0.0, 0.1, 1.0, 5.0]),
    q_log_scale=st.sampled_from([0.0, 1.0, 3.0]),
)
def test_bounds_hold_for_random_batches(
    d, seed, diagonal, dtype, eps, beta_frac, mean_scale, param_scale, q_log_scale
):
    gen = torch.Generator().manual_seed(seed)
    beta = eps * beta_frac
    if dtype == torch.float32 and not diagonal:
        # float32 triangular solves lose ~cond(A_q) ulps; with log-diagonal scale 3 and d = 50,
        # cond(A_q) reaches 1e8 and no float32 result is accurate (documented in kl.py)
        q_log_scale = min(q_log_scale, 1.0)
    mean_p, tril_p, q_mean, q_cov = _inputs(
        gen, 12, d, dtype, diagonal, mean_scale, param_scale, q_log_scale
    )
    if not q_in_domain(q_mean, q_cov, diagonal):
        # outside the stated domain (the KL is not resolved in this dtype): a clear error
        with pytest.raises(ValueError, match="ill-conditioned|too far"):
            PF.entropy_kl_projection(mean_p, tril_p, q_mean, q_cov, eps, beta)
        return
    mean, cov = PF.entropy_kl_projection(mean_p, tril_p, q_mean, q_cov, eps, beta)
    assert mean.dtype == dtype and cov.dtype == dtype
    assert cov.shape == q_cov.shape
    _check_bounds(mean, cov, q_mean, q_cov, eps, beta, diagonal, dtype)
    mean2, cov2 = PF.kl_projection(mean_p, tril_p, q_mean, q_cov, eps)
    _check_bounds(mean2, cov2, q_mean, q_cov, eps, None, diagonal, dtype)


def test_thousands_of_random_batches_both_dtypes():
    gen = torch.Generator().manual_seed(1234)
    checked = refused = 0
    for it in range(400):
        d = int(torch.randint(1, 51, (1,), generator=gen))
        dtype = (torch.float32, torch.float64)[it % 2]
        diagonal = it % 4 < 2
        eps = float(torch.empty(1).uniform_(0.01, 1.0, generator=gen))
        beta = eps * float(torch.rand(1, generator=gen)) * 0.99
        args = _inputs(gen, 8, d, dtype, diagonal, 3.0, 2.0, 1.0)
        if not q_in_domain(args[2], args[3], diagonal):
            with pytest.raises(ValueError, match="ill-conditioned|too far"):
                PF.entropy_kl_projection(*args, eps, beta)
            refused += 8
            continue
        mean, cov = PF.entropy_kl_projection(*args, eps, beta)
        _check_bounds(mean, cov, args[2], args[3], eps, beta, diagonal, dtype)
        checked += 8
    assert checked + refused == 3200 and checked >= 2800, (checked, refused)


@pytest.mark.parametrize("diagonal", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_special_cases(diagonal, dtype):
    gen = torch.Generator().manual_seed(0)
    d, eps, beta = 6, 0.1, 0.05
    proj = GaussianEntropyKLProjection(eps, beta)
    q_mean = torch.randn(d, generator=gen, dtype=dtype)
    q_cov = (
        torch.rand(d, generator=gen, dtype=dtype) + 0.5
        if diagonal
        else random_tril(gen, (), d, dtype)
    )
    mean_q_p, tril_q_p = proj.inverse(q_mean, q_cov)
    cases = {
        "mean equals q's, cov far larger": (
            mean_q_p,
            tril_q_p + 5 * _diag_bump(tril_q_p, diagonal),
        ),
        "mean equals q's, cov far smaller": (
            mean_q_p,
            tril_q_p - 8 * _diag_bump(tril_q_p, diagonal),
        ),
        "cov equals q's, mean far away": (mean_q_p + 50.0, tril_q_p),
        "cov equals q's, mean equals q's": (mean_q_p, tril_q_p),
        "both far": (mean_q_p - 30.0, tril_q_p + 3.0),
    }
    for name, (mp, tp) in cases.items():
        mean, cov = proj(mp, tp, q_mean, q_cov)
        kl = _check_bounds(mean, cov, q_mean, q_cov, eps, beta, diagonal, dtype)
        if name == "cov equals q's, mean far away":
            # only the mean moves, and it lands exactly on the boundary
            torch.testing.assert_close(cov, q_cov)
            assert kl.item() == pytest.approx(eps, rel=1e-4 if dtype == torch.float32 else 1e-9)
        if name == "cov equals q's, mean equals q's":
            torch.testing.assert_close(mean, q_mean, rtol=0, atol=0)


def _diag_bump(tril_param, diagonal):
    if diagonal:
        return torch.ones_like(tril_param)
    return torch.diag_embed(torch.ones_like(torch.diagonal(tril_param, dim1=-2, dim2=-1)))


@settings(max_examples=60, deadline=None)
@given(d=st.integers(1, 30), seed=st.integers(0, 2**31 - 1), diagonal=st.booleans(), dtype=dtypes)
def test_feasible_inputs_come_back_unchanged(d, seed, diagonal, dtype):
    gen = torch.Generator().manual_seed(seed)
    eps, beta = 0.5, 0.2
    mean_p, tril_p, q_mean, q_cov = _inputs(gen, 10, d, dtype, diagonal, 0.0, 0.0, 1.0)
    # shrink a random update until it is feasible: small perturbations of q
    mean_p = q_mean + 0.01 * torch.randn(mean_p.shape, generator=gen, dtype=dtype) / math.sqrt(d)
    base_mean, base_tril = PF.entropy_kl_inverse(q_mean, q_cov)
    tril_p = base_tril + 0.01 * torch.randn(base_tril.shape, generator=gen, dtype=dtype) / d
    if diagonal:
        cov_in = tril_p.exp()
    else:
        cov_in = tril_p.tril(-1) + torch.diag_embed(torch.diagonal(tril_p, dim1=-2, dim2=-1).exp())
    kl, ent = reference_kl(mean_p, cov_in, q_mean, q_cov, diagonal)
    feasible = (kl <= eps) & (ent <= beta)
    assert feasible.any()
    mean, cov = PF.entropy_kl_projection(mean_p, tril_p, q_mean, q_cov, eps, beta)
    torch.testing.assert_close(mean[feasible], mean_p[feasible], rtol=0, atol=0)
    torch.testing.assert_close(cov[feasible], cov_in[feasible])


@pytest.mark.parametrize("diagonal", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_inverse_round_trips(diagonal, dtype):
    gen = torch.Generator().manual_seed(3)
    # float32 with a full q: log-diagonal scale 1, where q stays within the float32 domain
    q_log_scale = 1.0 if dtype == torch.float32 and not diagonal else 2.0
    _, _, q_mean, q_cov = _inputs(gen, 20, 17, dtype, diagonal, 0.0, 0.0, q_log_scale)
    for proj in (GaussianEntropyKLProjection(0.1, 0.05), GaussianKLProjection(0.1)):
        mean, cov = proj(*proj.inverse(q_mean, q_cov), q_mean, q_cov)
        torch.testing.assert_close(mean, q_mean)
        torch.testing.assert_close(cov, q_cov)


@pytest.mark.parametrize("diagonal", [True, False])
def test_gradcheck_all_branches_float64(diagonal):
    gen = torch.Generator().manual_seed(5)
    d, eps, beta = 3, 0.1, 0.05
    for mean_scale, param_scale in [(0.0, 0.0), (0.01, 0.02), (3.0, 0.02), (0.01, 2.0), (3.0, 2.0)]:
        mean_p, tril_p, q_mean, q_cov = _inputs(
            gen, 2, d, torch.float64, diagonal, mean_scale, param_scale, 0.5
        )
        if mean_scale == 0.0:  # identical to q: the inactive branch
            mean_p, tril_p = PF.entropy_kl_inverse(q_mean, q_cov)
        inputs = tuple(t.detach().clone().requires_grad_(True) for t in (mean_p, tril_p, q_mean))

        def f(mp, tp, qm):
            return PF.entropy_kl_projection(mp, tp, qm, q_cov, eps, beta)

        def g(mp, tp, qm):
            return PF.kl_projection(mp, tp, qm, q_cov, eps)

        assert torch.autograd.gradcheck(f, inputs)
        assert torch.autograd.gradcheck(g, inputs)
        if diagonal:
            assert torch.autograd.gradgradcheck(f, inputs)


@pytest.mark.parametrize("diagonal", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_extreme_inputs_give_finite_values_and_gradients(diagonal, dtype):
    d, eps, beta = 100, 0.1, 0.05
    q_mean = torch.zeros(2, d, dtype=dtype)
    if diagonal:
        q_cov = torch.stack([torch.full((d,), math.exp(-20)), torch.full((d,), math.exp(20))])
        q_cov = q_cov.to(dtype)
        tril_p = torch.stack([torch.full((d,), 20.0), torch.full((d,), -20.0)]).to(dtype)
    else:
        eye = torch.eye(d, dtype=dtype)
        q_cov = torch.stack([eye * math.exp(-20), eye * math.exp(20)])
        tril_p = torch.stack([eye * 20.0, eye * -20.0]) + 0.1 * torch.ones(d, d, dtype=dtype).tril(
            -1
        )
    mean_p = torch.full((2, d), 1e4, dtype=dtype)
    mean_p.requires_grad_(True)
    tril_p.requires_grad_(True)
    mean, cov = PF.entropy_kl_projection(mean_p, tril_p, q_mean, q_cov, eps, beta)
    (
        mean.sum() + cov.log().nan_to_num(0.0, 0.0, 0.0).sum()
        if diagonal
        else mean.sum() + cov.sum()
    ).backward()
    assert torch.isfinite(mean).all() and torch.isfinite(cov).all()
    assert torch.isfinite(mean_p.grad).all() and torch.isfinite(tril_p.grad).all()
    if dtype == torch.float64:
        _check_bounds(mean.detach(), cov.detach(), q_mean, q_cov, eps, beta, diagonal, dtype)


@pytest.mark.parametrize("diagonal", [True, False])
def test_gradient_ascent_never_leaves_the_constraint_set(diagonal):
    """Maximise a linear-quadratic objective far outside the trust region through the layer."""
    gen = torch.Generator().manual_seed(11)
    d, eps, beta = 4, 0.1, 0.02
    proj = GaussianEntropyKLProjection(eps, beta)
    _, _, q_mean, q_cov = _inputs(gen, 1, d, torch.float64, diagonal, 0, 0, 0.5)
    target = torch.full((d,), 10.0, dtype=torch.float64)
    mean_p, tril_p = (t.clone().requires_grad_(True) for t in proj.inverse(q_mean, q_cov))
    opt = torch.optim.Adam([mean_p, tril_p], lr=0.05)
    for _ in range(200):
        mean, cov = proj(mean_p, tril_p, q_mean, q_cov)
        var = cov.square() if diagonal else torch.diagonal(cov @ cov.transpose(-2, -1), 0, -2, -1)
        # E[-||x - target||^2] rewards moving the mean and shrinking the covariance
        objective = -((mean - target).square() + var).sum()
        opt.zero_grad()
        (-objective).backward()
        opt.step()
        with torch.no_grad():
            kl = _check_bounds(
                *proj(mean_p, tril_p, q_mean, q_cov),
                q_mean,
                q_cov,
                eps,
                beta,
                diagonal,
                torch.float64,
            )
    assert kl.item() == pytest.approx(eps, rel=1e-6)  # the optimum is on the KL boundary


def test_vmap_and_batch_agree():
    gen = torch.Generator().manual_seed(2)
    for diagonal in (True, False):
        args = _inputs(gen, 6, 5, torch.float64, diagonal, 2.0, 1.0, 1.0)
        batched = PF.entropy_kl_projection(*args, 0.1, 0.05)
        vmapped = torch.func.vmap(lambda *a: PF.entropy_kl_projection(*a, 0.1, 0.05))(*args)
        for b, v in zip(batched, vmapped):
            torch.testing.assert_close(b, v)


def test_bad_arguments_name_the_parameter():
    q_mean, q_std = torch.zeros(3), torch.ones(3)
    with pytest.raises(ValueError, match=r"eps must be > 0"):
        GaussianEntropyKLProjection(0.0, 0.0)
    with pytest.raises(ValueError, match=r"beta must be >= 0"):
        GaussianEntropyKLProjection(0.1, -0.1)
    with pytest.raises(ValueError, match=r"beta must be < eps"):
        GaussianEntropyKLProjection(0.1, 0.1)
    with pytest.raises(ValueError, match=r"eps must be > 0"):
        GaussianKLProjection(-1.0)
    proj = GaussianEntropyKLProjection(0.1, 0.05)
    with pytest.raises(ValueError, match=r"mean_param"):
        proj(torch.zeros(4), torch.zeros(3), q_mean, q_std)
    with pytest.raises(ValueError, match=r"tril_param"):
        proj(torch.zeros(3), torch.zeros(3, 4), q_mean, q_std)
    with pytest.raises(ValueError, match=r"q_scale_tril"):
        proj(torch.zeros(3), torch.zeros(3), q_mean, torch.ones(4))
    with pytest.raises(ValueError, match=r"q_scale_tril.*positive"):
        proj(torch.zeros(3), torch.zeros(3), q_mean, torch.tensor([1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match=r"q_scale_tril.*positive"):
        proj(torch.zeros(3), torch.zeros(3, 3), q_mean, -torch.eye(3))


@pytest.mark.parametrize("paper_rule", [True, False])
def test_kl_step_diag_is_the_projections_kl_step(paper_rule):
    gen = torch.Generator().manual_seed(3)
    mean, log_std = 2 * torch.randn(64, 5, generator=gen), torch.randn(64, 5, generator=gen)
    q_mean, q_std = torch.randn(64, 5, generator=gen), torch.rand(64, 5, generator=gen) + 0.2
    eps, beta = 0.1, 0.05
    if paper_rule:
        expected = PF.entropy_kl_projection(mean, log_std, q_mean, q_std, eps, beta)
        log_std = log_std + PF.entropy_loss_shift(log_std, q_std.log(), beta).unsqueeze(-1)
    else:
        expected = PF.kl_projection(mean, log_std, q_mean, q_std, eps)
    eps_t = torch.full((64,), eps, dtype=mean.dtype)
    got = PF.kl_step_diag(mean, log_std, q_mean, q_std.log(), eps_t, paper_rule=paper_rule)
    torch.testing.assert_close(got, expected, rtol=0, atol=0)
    assert bool((PF.gaussian_kl_diag(*got, q_mean, q_std) <= eps * (1 + 1e-5)).all())


def test_kl_step_diag_takes_the_rule_row_by_row():
    gen = torch.Generator().manual_seed(4)
    mean, log_std = 2 * torch.randn(32, 3, generator=gen), torch.randn(32, 3, generator=gen)
    q_mean, q_log_std = torch.randn(32, 3, generator=gen), 0.3 * torch.randn(32, 3, generator=gen)
    eps = torch.full((32,), 0.1)
    rows = torch.rand(32, generator=gen) < 0.5
    got = PF.kl_step_diag(mean, log_std, q_mean, q_log_std, eps, paper_rule=rows)
    paper = PF.kl_step_diag(mean, log_std, q_mean, q_log_std, eps, paper_rule=True)
    kl_only = PF.kl_step_diag(mean, log_std, q_mean, q_log_std, eps, paper_rule=False)
    for g, p, k in zip(got, paper, kl_only, strict=True):
        assert torch.equal(g, torch.where(rows.unsqueeze(-1), p, k))
    assert not torch.equal(paper[1], kl_only[1])  # the two rules differ on these inputs
