"""The PyTorch model of the fused diagonal KL kernels (projection_layers/csrc/kl_diag_model.py)
against the reference projections: values and hand-derived gradients, every branch."""

import itertools

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from projection_layers import functional as PF
from projection_layers import kl as K
from projection_layers.csrc.kl_diag_model import (
    KLDiagProjection,
    branches,
    entropy_kl_diag,
    kl_diag,
)
from projection_layers.entropy import projected_log_std
from projection_layers.gaussian import LOG_2PI_E

F64 = torch.float64


def _rows(gen, rows, d, dtype=F64):
    """Rows in every regime: per row a random mean offset (exactly 0 for a quarter of the rows),
    a common log-std offset (shifts the entropy, either sign) and a spread of the log-stds."""

    def u(lo, hi):
        return lo + (hi - lo) * torch.rand(rows, 1, generator=gen, dtype=dtype)

    q_mean = torch.randn(rows, d, generator=gen, dtype=dtype)
    q_log_std = torch.randn(rows, d, generator=gen, dtype=dtype) * u(0.0, 2.0)
    q_std = q_log_std.exp()
    mean_scale = torch.where(u(0, 1) < 0.25, 0.0, 10.0 ** u(-3.0, 0.5))
    mean = q_mean + mean_scale * q_std * torch.randn(rows, d, generator=gen, dtype=dtype)
    offset = u(-1.0, 1.0) * 10.0 ** u(-2.0, 0.0)
    spread = 10.0 ** u(-2.5, 0.0)
    lam = q_log_std + offset + spread * torch.randn(rows, d, generator=gen, dtype=dtype)
    return mean, lam, q_mean, q_std


def _grads(fn, mean, lam, g_mean, g_std):
    mean = mean.detach().clone().requires_grad_()
    lam = lam.detach().clone().requires_grad_()
    out_mean, out_std = fn(mean, lam)
    loss = (out_mean * g_mean).sum() + (out_std * g_std).sum()
    g_mu, g_lam = torch.autograd.grad(loss, [mean, lam])
    return out_mean.detach(), out_std.detach(), g_mu, g_lam


def _assert_close(actual, expected, scale, rtol=1e-10, floor=1e-12, what=""):
    """|a - b| <= rtol |b| + floor * (row max |b| + scale_row): elementwise relative, with an
    absolute floor at rounding level of the row (gradient entries that are themselves tiny
    results of cancellation carry ~1e-16 x row-scale noise in both implementations)."""
    assert actual.shape == expected.shape
    assert torch.isfinite(actual).all(), what
    row = expected.abs().amax(-1, keepdim=True) + scale
    err = (actual - expected).abs()
    tol = rtol * expected.abs() + floor * row
    worst = (err / tol).max()
    assert worst <= 1.0, f"{what}: max err/tol = {float(worst):.3g}"


def _compare(entropy, mean, lam, q_mean, q_std, eps, beta, gen, reference=None, **tol):
    dtype = mean.dtype
    g_mean = torch.randn(mean.shape, generator=gen, dtype=dtype)
    g_std = torch.randn(mean.shape, generator=gen, dtype=dtype)
    if reference is None:
        if entropy:

            def reference(m, lm):
                return PF.entropy_kl_projection(m, lm, q_mean, q_std, eps, beta)
        else:

            def reference(m, lm):
                return PF.kl_projection(m, lm, q_mean, q_std, eps)

    if entropy:

        def model(m, lm):
            return entropy_kl_diag(m, lm, q_mean, q_std, eps, beta)
    else:

        def model(m, lm):
            return kl_diag(m, lm, q_mean, q_std, eps)

    ref = _grads(reference, mean, lam, g_mean, g_std)
    got = _grads(model, mean, lam, g_mean, g_std)
    y_scale = (g_std * ref[1]).abs().amax(-1, keepdim=True)
    gm_scale = g_mean.abs().amax(-1, keepdim=True)
    names = ("mean", "std", "grad mean", "grad lam")
    scales = (0.0, 0.0, gm_scale, y_scale)
    for a, b, s, name in zip(got, ref, scales, names, strict=True):
        assert torch.isfinite(b).all(), f"reference {name} not finite"
        _assert_close(a, b, s, what=name, **tol)


def _unvalidated_entropy_kl(q_mean, q_std, eps, beta):
    """entropy_kl_projection's diagonal path without its argument checks (allows beta >= eps)."""
    d = q_mean.shape[-1]
    q_log_std = q_std.log()
    eps_t = torch.as_tensor(eps, dtype=q_mean.dtype)
    c = 0.5 * d * LOG_2PI_E + q_log_std.sum(-1) - torch.as_tensor(beta, dtype=q_mean.dtype)

    def reference(m, lm):
        return K._dampen_diag(m, projected_log_std(lm, c), q_mean, q_log_std, eps_t,
                              K._eta2_entropy_kl)  # fmt: skip

    return reference


def _unvalidated_kl(q_mean, q_std, eps):
    eps_t = torch.as_tensor(eps, dtype=q_mean.dtype)

    def reference(m, lm):
        return K._dampen_diag(m, lm, q_mean, q_std.log(), eps_t, K._eta2_kl)

    return reference


@settings(max_examples=100, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    d=st.integers(1, 40),
    rows=st.integers(1, 12),
    eps=st.floats(1e-3, 2.0),
    beta_frac=st.floats(0.0, 0.99),
    entropy=st.booleans(),
)
def test_matches_reference_random(seed, d, rows, eps, beta_frac, entropy):
    gen = torch.Generator().manual_seed(seed)
    mean, lam, q_mean, q_std = _rows(gen, rows, d)
    _compare(entropy, mean, lam, q_mean, q_std, eps, beta_frac * eps, gen)


@pytest.mark.parametrize("entropy", [True, False])
@pytest.mark.parametrize("d", [1, 2, 7, 40])
def test_every_branch_hit_and_matches(entropy, d):
    gen = torch.Generator().manual_seed(1234 + d)
    mean, lam, q_mean, q_std = _rows(gen, 600, d)
    eps = 0.1 + 0.4 * torch.rand(600, generator=gen, dtype=F64)  # per-row bounds
    beta = eps * torch.rand(600, generator=gen, dtype=F64) * 0.99
    br = branches(mean, lam, q_mean, q_std, eps, beta if entropy else None)
    kept = br["active"] & ~br["move"]
    for ent in [True, False] if entropy else [False]:
        on = br["ent"] == ent
        assert (on & ~br["active"]).any(), f"inactive, shift={ent}"
        assert (on & br["move"]).any(), f"mean moved, shift={ent}"
        assert (on & kept).any(), f"mean kept, shift={ent}"
    if entropy:
        assert (br["active"] & br["e_pos"]).any() and (br["active"] & ~br["e_pos"]).any()
    _compare(entropy, mean, lam, q_mean, q_std, eps, beta, gen)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_extremes_finite(dtype):
    """log-stds of +-20 (pi's and q's, uniform or mixed per row), means equal to q's or far."""
    gen = torch.Generator().manual_seed(7)
    d = 5
    signs = torch.tensor([1.0, -1.0, 1.0, -1.0, 0.5], dtype=F64)
    rows = []
    for q_ls, ls, mean_scale, mixed in itertools.product(
        [-20.0, 0.0, 20.0], [-20.0, 0.0, 20.0], [0.0, 1e-3, 1.0, 1e3], [False, True]
    ):
        q_log_std = torch.full((d,), q_ls, dtype=F64) * (signs.flip(0) if mixed else 1.0)
        lam = torch.full((d,), ls, dtype=F64) * (signs if mixed else 1.0)
        q_mean = torch.randn(d, generator=gen, dtype=F64)
        mean = q_mean + mean_scale * q_log_std.exp() * torch.randn(d, generator=gen, dtype=F64)
        rows.append((mean, lam, q_mean, q_log_std.exp()))
    mean, lam, q_mean, q_std = (torch.stack(t).to(dtype) for t in zip(*rows, strict=True))
    for entropy, (eps, beta) in itertools.product([True, False], [(0.1, 0.05), (1.0, 0.0)]):
        br = branches(mean, lam, q_mean, q_std, eps, beta if entropy else None)
        assert br["active"].any() and (~br["active"]).any() and br["move"].any()
        if dtype == torch.float64:
            _compare(entropy, mean, lam, q_mean, q_std, eps, beta, gen)
            continue
        # float32: everything finite (the reference's gradient is NaN on the rows with
        # |rho| = 40 on both sides, where d std / d eta2 ~ 1e43 overflows); values match
        g_mean, g_std = (torch.randn(mean.shape, generator=gen).to(dtype) for _ in range(2))
        if entropy:
            model = lambda m, lm: entropy_kl_diag(m, lm, q_mean, q_std, eps, beta)  # noqa: E731
            ref = PF.entropy_kl_projection(mean, lam, q_mean, q_std, eps, beta)
        else:
            model = lambda m, lm: kl_diag(m, lm, q_mean, q_std, eps)  # noqa: E731
            ref = PF.kl_projection(mean, lam, q_mean, q_std, eps)
        got = _grads(model, mean, lam, g_mean, g_std)
        assert all(torch.isfinite(t).all() for t in got)
        for a, b in zip(got[:2], ref, strict=True):
            _assert_close(a, b, 0.0, rtol=1e-5, floor=1e-6)


def test_clamped_branches_entropy_rule():
    """beta > eps (rejected by the public API) makes e > eps possible, so eta2 clamps to 0 and
    to 1 and the mean ratio clamps to tiny; compared with the reference's unvalidated path."""
    gen = torch.Generator().manual_seed(3)
    rows, d, eps = 400, 4, 0.1
    beta = 3 * eps
    q_mean = torch.randn(rows, d, generator=gen, dtype=F64)
    q_log_std = 0.3 * torch.randn(rows, d, generator=gen, dtype=F64)
    q_std = q_log_std.exp()
    e_target = eps * (1.05 + 1.9 * torch.rand(rows, 1, generator=gen, dtype=F64))
    z = torch.randn(rows, d, generator=gen, dtype=F64)
    z = z - z.mean(-1, keepdim=True)
    lam = q_log_std - e_target / d + 0.6 * torch.rand(rows, 1, generator=gen, dtype=F64) * z
    m_target = 2.5 * eps * torch.rand(rows, 1, generator=gen, dtype=F64)
    direction = torch.randn(rows, d, generator=gen, dtype=F64)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    mean = q_mean + (2 * m_target).sqrt() * direction * q_std
    br = branches(mean, lam, q_mean, q_std, eps, beta)
    assert br["eta_low"].any() and br["eta_high"].any() and br["ratio_clamped"].any()
    assert (br["eta_high"] & br["move"] & ~br["ratio_clamped"]).any()
    reference = _unvalidated_entropy_kl(q_mean, q_std, eps, beta)
    _compare(True, mean, lam, q_mean, q_std, eps, beta, gen, reference=reference)


def test_clamped_branches_kl_rule():
    """eps < 0 (rejected by the public API): eta2 clamps to 0 and the mean ratio to tiny."""
    gen = torch.Generator().manual_seed(4)
    mean, lam, q_mean, q_std = _rows(gen, 50, 6)
    mean = mean + 0.1 * q_std  # m > 0 in every row
    eps = -0.05
    br = branches(mean, lam, q_mean, q_std, eps)
    assert br["eta_low"].all() and br["ratio_clamped"].all()
    reference = _unvalidated_kl(q_mean, q_std, eps)
    _compare(False, mean, lam, q_mean, q_std, eps, 0.0, gen, reference=reference)


def test_identity_rows_exact():
    """Rows with KL <= eps and no entropy shift come back bit for bit."""
    gen = torch.Generator().manual_seed(5)
    q_mean = torch.randn(8, 3, generator=gen, dtype=F64)
    q_std = torch.rand(8, 3, generator=gen, dtype=F64) + 0.5
    mean, lam = PF.entropy_kl_inverse(q_mean, q_std)
    out_mean, out_std = entropy_kl_diag(mean, lam, q_mean, q_std, 0.1, 0.05)
    assert torch.equal(out_mean, mean)
    torch.testing.assert_close(out_std, q_std, rtol=1e-15, atol=0)


@pytest.mark.parametrize("entropy", [True, False])
@pytest.mark.parametrize("kind", ["mixed", "clamped"])
def test_gradcheck(entropy, kind):
    gen = torch.Generator().manual_seed(11 if entropy else 12)
    if kind == "mixed":
        mean, lam, q_mean, q_std = _rows(gen, 24, 3)
        eps = torch.full((24,), 0.1, dtype=F64)
        beta = torch.full((24,), 0.05 if entropy else 0.0, dtype=F64)
    else:  # eta2 and ratio clamps (unvalidated bounds), away from the kinks
        mean, lam, q_mean, q_std = _rows(gen, 24, 3)
        mean = mean + 0.5 * q_std
        eps = torch.full((24,), 0.1 if entropy else -0.05, dtype=F64)
        beta = torch.full((24,), 3.0 if entropy else 0.0, dtype=F64)
        lam = q_std.log() - 0.6 + 0.2 * torch.randn(lam.shape, generator=gen, dtype=F64)
    br = branches(mean, lam, q_mean, q_std, eps, beta if entropy else None)
    if kind == "mixed":
        assert br["active"].any() and (~br["active"]).any() and br["move"].any()
    else:
        assert (br["eta_low"] | br["eta_high"]).any()

    def fn(m, lm):
        return KLDiagProjection.apply(m, lm, q_mean, q_std, eps, beta, entropy)

    inputs = (mean.clone().requires_grad_(), lam.clone().requires_grad_())
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-7, rtol=1e-6)
