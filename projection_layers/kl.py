r"""KL trust-region projections of Sec. 3: dampen the covariance, then the mean.

Let :math:`\pi = \mathcal N(\mu, \Sigma)`, :math:`q = \mathcal N(\mu_q, \Sigma_q)` and
:math:`\mathrm{KL}(\pi\|q) = m + r + e` (mean, rotation and entropy parts, see
:mod:`projection_layers.gaussian`). If :math:`\mathrm{KL} \le \epsilon` the input is returned
unchanged. Otherwise

1. the covariance is interpolated, :math:`\Sigma' = (1-\eta_2)\Sigma_q + \eta_2\Sigma`, which makes
   the rotation part exactly linear, :math:`r' = \eta_2 r`;
2. the mean is interpolated, :math:`\mu' = \mu_q + \eta_1(\mu-\mu_q)`, with
   :math:`\eta_1 = \sqrt{t_1/m}`, :math:`t_1 = \epsilon - e' - r'`, if :math:`m > t_1`
   (:math:`m' = \eta_1^2 m = t_1`, so the KL is then exactly :math:`\epsilon`).

Why the bound holds. :math:`-\log|\cdot|` is convex, so
:math:`e(\Sigma') \le \eta_2\, e(\Sigma)`, and :math:`c(\Sigma) = r + e = \mathrm{KL}(\mathcal
N(\mu_q,\Sigma)\|q)` is convex in :math:`\eta_2` with :math:`c(0) = 0`, so
:math:`c(\Sigma') \le \eta_2\, c(\Sigma)`. Each projection picks :math:`\eta_2 \in (0, 1)` so that
:math:`r' + e' \le \epsilon`; then :math:`t_1 \ge 0` and the mean step brings the total to at most
:math:`\epsilon`.

When the result lies strictly inside. If after step 1 the mean part is already small
(:math:`m \le t_1`) the mean is kept and :math:`\mathrm{KL} = m + r' + e' < \epsilon`; the
interpolation itself is exact only for the rotation part (:math:`e' < \eta_2 e` unless
:math:`\Sigma \propto \Sigma_q`), which is the slack the paper describes (the equation
:math:`x + \log x = y`). Whenever the mean moves (:math:`m > t_1`) the KL is exactly
:math:`\epsilon`.

Numerics. The diagonal case runs in log-std space (``logaddexp``/``expm1``), so log-stds of
:math:`\pm 20` stay finite in float32. The full case gets the Cholesky factor of
:math:`\Sigma' = A_q[(1-\eta_2)I + \eta_2 MM^T]A_q^T`, :math:`M = A_q^{-1}A`, from a QR
decomposition of :math:`[\sqrt{1-\eta_2}\,I;\ \sqrt{\eta_2}M^T]`, which never squares M (a
Cholesky of :math:`MM^T` would fail for ill-conditioned inputs). Both sides of every
``torch.where`` are computed on safe operands, so inactive branches give zero, not NaN, gradients.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from ._fast import kl_diag_projection_fast
from ._ops import interpolate_log_std, shrink_mean
from .entropy import entropy_loss_shift
from .exact import dampen_exact_diag, dampen_exact_full, exact_diag_inside_std
from .gaussian import kl_parts_log_std, whitened_kl_parts
from .validation import (
    as_bound,
    check_cholesky_diagonal,
    check_eps_beta,
    check_last_dim,
    check_positive,
    covariance_kind,
    is_plain_eager,
    validate_args_enabled,
)

# eta2 from (m, r, e, eps, active): the covariance share of the KL budget.
Eta2Rule = Callable[[Tensor, Tensor, Tensor, Tensor, Tensor], Tensor]


def _eta2_entropy_kl(m: Tensor, r: Tensor, e: Tensor, eps: Tensor, active: Tensor) -> Tensor:
    r"""Sec. 3: :math:`t_2 = r\,\frac{\epsilon-\max(e,0)}{m+r}`, so
    :math:`\eta_2 = t_2/r = \frac{\epsilon - \max(e, 0)}{m + r}`.

    With :math:`e \le \beta < \epsilon` (the entropy projection ran first) and
    :math:`m + r + e > \epsilon` this lies in (0, 1), and
    :math:`r' + e' \le \eta_2(r + \max(e,0)) \le \epsilon`.
    """
    denom = torch.where(active, m + r, torch.ones_like(m))
    return torch.where(active, (eps - e.clamp_min(0)) / denom, torch.zeros_like(m))


def _eta2_kl(m: Tensor, r: Tensor, e: Tensor, eps: Tensor, active: Tensor) -> Tensor:
    r"""KL only: :math:`\eta_2 = \epsilon/(m + c)` with :math:`c = r + e \ge 0`, so that
    :math:`c(\Sigma') \le \eta_2 c = \epsilon\, c/(m+c)` (convexity) and the mean keeps the rest."""
    denom = torch.where(active, m + r + e, torch.ones_like(m))
    return torch.where(active, eps / denom, torch.zeros_like(m))


def _mean_step(
    mean: Tensor, q_mean: Tensor, m: Tensor, cov_kl: Tensor, eps: Tensor, active: Tensor
) -> Tensor:
    """Step 2: shrink the mean so that m' = eps - (r' + e') where the KL still exceeds eps."""
    return shrink_mean(mean, q_mean, m, cov_kl, eps, active & (m > eps - cov_kl))


def _dampen_diag(
    mean: Tensor,
    log_std: Tensor,
    q_mean: Tensor,
    q_log_std: Tensor,
    eps: Tensor,
    eta2_rule: Eta2Rule,
) -> tuple[Tensor, Tensor]:
    m, r, e = kl_parts_log_std(mean, log_std, q_mean, q_log_std)
    active = (m + r + e) > eps
    eta2 = eta2_rule(m, r, e, eps, active).clamp(0.0, 1.0)
    new_log_std = interpolate_log_std(log_std, q_log_std, eta2, active)
    m2, r2, e2 = kl_parts_log_std(mean, new_log_std, q_mean, q_log_std)
    new_mean = _mean_step(mean, q_mean, m, r2 + e2, eps, active)
    return new_mean, new_log_std.exp()


def _dampen_full(
    mean: Tensor,
    scale_tril: Tensor,
    log_diag: Tensor,
    q_mean: Tensor,
    q_scale_tril: Tensor,
    eps: Tensor,
    eta2_rule: Eta2Rule,
) -> tuple[Tensor, Tensor]:
    d = mean.shape[-1]
    batch, q_tril, rel, m, r, e = whitened_kl_parts(
        mean, scale_tril, log_diag, q_mean, q_scale_tril
    )
    active = (m + r + e) > eps
    eta2 = eta2_rule(m, r, e, eps, active).clamp(0.0, 1.0)
    # safe operand: sqrt'(0) is infinite, and 0 * inf poisons the gradient of inactive elements
    eta2_s = torch.where(active, eta2, torch.full_like(eta2, 0.5))
    # chol((1 - eta2) I + eta2 M M^T) from QR of [sqrt(1 - eta2) I; sqrt(eta2) M^T]
    eye = torch.eye(d, dtype=mean.dtype, device=mean.device).expand(*batch, d, d)
    stacked = torch.cat(
        [
            torch.sqrt(1.0 - eta2_s)[..., None, None] * eye,
            torch.sqrt(eta2_s)[..., None, None] * rel.transpose(-2, -1),
        ],
        dim=-2,
    )
    upper = torch.linalg.qr(stacked, mode="reduced").R
    sign = torch.where(torch.diagonal(upper, dim1=-2, dim2=-1) < 0, -1.0, 1.0).to(mean.dtype)
    inner = (sign.unsqueeze(-1) * upper).transpose(-2, -1)
    inner_log_diag = torch.diagonal(inner, dim1=-2, dim2=-1).abs().log()
    r2 = 0.5 * (inner.square().sum((-2, -1)) - d)
    e2 = -inner_log_diag.sum(-1)
    new_tril = torch.where(active[..., None, None], q_tril @ inner, scale_tril.expand(*batch, d, d))
    new_mean = _mean_step(mean.expand(*batch, d), q_mean, m, r2 + e2, eps, active)
    return new_mean, new_tril


_Q_STD = "q_scale_tril (q's std)"  # the name in errors about a diagonal q


def _check_shapes(
    mean_param: Tensor, tril_param: Tensor, q_mean: Tensor, q_scale_tril: Tensor
) -> bool:
    """Check the shapes; True for a diagonal Gaussian."""
    diagonal = covariance_kind(q_mean, q_scale_tril)
    d = q_mean.shape[-1]
    check_last_dim("mean_param", mean_param, d)
    check_last_dim("tril_param", tril_param, d, trailing=1 if diagonal else 2)
    return diagonal


def _check_q(diagonal: bool, q_scale_tril: Tensor) -> None:
    """Check q's Cholesky diagonal (or std): positive and finite."""
    if diagonal:
        check_cholesky_diagonal(_Q_STD, q_scale_tril)
    else:
        check_cholesky_diagonal("q_scale_tril", torch.diagonal(q_scale_tril, dim1=-2, dim2=-1))


def _fused_q_name() -> str | None:
    """The name the fused kernels raise under for a bad q std (they check it as they read it),
    or None where value checks are off."""
    return _Q_STD if validate_args_enabled() else None


def _entropy_kl_diag(
    mean: Tensor,
    lam: Tensor,
    q_mean: Tensor,
    q_std: Tensor,
    eps: Tensor,
    beta: Tensor,
    exact: bool,
) -> tuple[Tensor, Tensor]:
    """Diagonal :func:`entropy_kl_projection` as eager tensor ops (the reference)."""
    q_log_std = q_std.log()
    log_std = lam + entropy_loss_shift(lam, q_log_std, beta).unsqueeze(-1)
    dampen = dampen_exact_diag if exact else _dampen_diag
    return dampen(mean, log_std, q_mean, q_log_std, eps, _eta2_entropy_kl)


def _kl_diag(
    mean: Tensor, lam: Tensor, q_mean: Tensor, q_std: Tensor, eps: Tensor, exact: bool
) -> tuple[Tensor, Tensor]:
    """Diagonal :func:`kl_projection` as eager tensor ops (the reference)."""
    dampen = dampen_exact_diag if exact else _dampen_diag
    return dampen(mean, lam, q_mean, q_std.log(), eps, _eta2_kl)


def _refine_entropy_kl(mean, lam, q_mean, q_std, eps, beta, eta_lo, kernels) -> Tensor:
    """The exact variant's std on rows where the closed form lands inside (see
    :func:`~projection_layers._fast.kl_diag_projection_fast`)."""
    return exact_diag_inside_std(mean, lam, q_mean, q_std, eps, beta, eta_lo, True, kernels)


def _refine_kl(mean, lam, q_mean, q_std, eps, beta, eta_lo, kernels) -> Tensor:
    return exact_diag_inside_std(mean, lam, q_mean, q_std, eps, beta, eta_lo, False, kernels)


def entropy_kl_projection(
    mean_param: Tensor,
    tril_param: Tensor,
    q_mean: Tensor,
    q_scale_tril: Tensor,
    eps: float | Tensor,
    beta: float | Tensor,
    exact: bool = False,
) -> tuple[Tensor, Tensor]:
    r"""The combined projection of Sec. 3: entropy bound (Prop. 2), then KL bound.

    Returns :math:`\pi` with :math:`\mathrm{KL}(\pi\|q) \le \epsilon` (Eq. 2) and
    :math:`\mathcal H(q) - \mathcal H(\pi) \le \beta` (Eq. 3) for every batch element; inputs that
    already satisfy both come back unchanged. See the module docstring for why the bound holds and
    when the result lies strictly inside it.

    Args:
        mean_param: unconstrained mean ``[..., d]``.
        tril_param: ``[..., d, d]`` (diagonal: :math:`\lambda`, the log Cholesky diagonal before
            projection; strictly lower part: off-diagonal entries; upper part ignored), or
            :math:`\lambda` ``[..., d]`` for diagonal covariances.
        q_mean: mean of q ``[..., d]``.
        q_scale_tril: Cholesky factor of q ``[..., d, d]``, or q's std ``[..., d]`` (diagonal case).
        eps: KL bound, > 0.
        beta: entropy-loss bound, in [0, eps).
        exact: if True, land on :math:`\mathrm{KL} = \epsilon` whenever the KL bound is active:
            where the closed form keeps the mean, the covariance interpolation solves
            :math:`r_q + e_q = \epsilon - m_q` instead (see :mod:`projection_layers.exact`).

    Returns:
        ``(mean, scale_tril)``, or ``(mean, std)`` in the diagonal case.

    Raises:
        ValueError: on eps <= 0, beta < 0, beta >= eps, mismatched shapes, or a non-positive
            diagonal in ``q_scale_tril``.
    """
    check_eps_beta(eps, beta)
    diagonal = _check_shapes(mean_param, tril_param, q_mean, q_scale_tril)
    if diagonal and is_plain_eager(mean_param):
        fused = kl_diag_projection_fast(
            mean_param,
            tril_param,
            q_mean,
            q_scale_tril,
            eps,
            beta,
            True,
            lambda m, lam: _entropy_kl_diag(
                m, lam, q_mean, q_scale_tril, as_bound(eps, q_mean), as_bound(beta, q_mean), False
            ),
            _refine_entropy_kl if exact else None,
            _fused_q_name(),
        )
        if fused is not None:
            return fused
    _check_q(diagonal, q_scale_tril)
    # the eager paths (the fused one passes eps and beta as they are)
    eps_t, beta_t = as_bound(eps, q_mean), as_bound(beta, q_mean)
    if diagonal:
        return _entropy_kl_diag(mean_param, tril_param, q_mean, q_scale_tril, eps_t, beta_t, exact)
    q_log_diag = torch.diagonal(q_scale_tril, dim1=-2, dim2=-1).log()
    lam = torch.diagonal(tril_param, dim1=-2, dim2=-1)
    log_diag = lam + entropy_loss_shift(lam, q_log_diag, beta_t).unsqueeze(-1)
    scale_tril = torch.tril(tril_param, -1) + torch.diag_embed(log_diag.exp())
    dampen_full = dampen_exact_full if exact else _dampen_full
    return dampen_full(
        mean_param, scale_tril, log_diag, q_mean, q_scale_tril, eps_t, _eta2_entropy_kl
    )


def kl_projection(
    mean_param: Tensor,
    tril_param: Tensor,
    q_mean: Tensor,
    q_scale_tril: Tensor,
    eps: float | Tensor,
    exact: bool = False,
) -> tuple[Tensor, Tensor]:
    r"""KL bound only: :math:`\mathrm{KL}(\pi\|q) \le \epsilon`, no entropy bound.

    The parameters map to a Gaussian by :math:`A_{ii} = \exp(\lambda_i)` (no entropy shift), then
    the covariance and mean are dampened as in Sec. 3, with the covariance's share of the budget
    :math:`\eta_2 = \epsilon/\mathrm{KL}` (see :func:`_eta2_kl`; the paper's rule needs
    :math:`e \le \beta < \epsilon`, which does not hold without an entropy bound).

    Args and returns as :func:`entropy_kl_projection`, without ``beta`` (``exact`` likewise).
    """
    check_positive("eps", eps)
    diagonal = _check_shapes(mean_param, tril_param, q_mean, q_scale_tril)
    if diagonal and is_plain_eager(mean_param):
        fused = kl_diag_projection_fast(
            mean_param,
            tril_param,
            q_mean,
            q_scale_tril,
            eps,
            0.0,
            False,
            lambda m, lam: _kl_diag(m, lam, q_mean, q_scale_tril, as_bound(eps, q_mean), False),
            _refine_kl if exact else None,
            _fused_q_name(),
        )
        if fused is not None:
            return fused
    _check_q(diagonal, q_scale_tril)
    eps_t = as_bound(eps, q_mean)
    if diagonal:
        return _kl_diag(mean_param, tril_param, q_mean, q_scale_tril, eps_t, exact)
    log_diag = torch.diagonal(tril_param, dim1=-2, dim2=-1)
    scale_tril = torch.tril(tril_param, -1) + torch.diag_embed(log_diag.exp())
    dampen_full = dampen_exact_full if exact else _dampen_full
    return dampen_full(mean_param, scale_tril, log_diag, q_mean, q_scale_tril, eps_t, _eta2_kl)


def entropy_kl_inverse(q_mean: Tensor, q_scale_tril: Tensor) -> tuple[Tensor, Tensor]:
    r"""Parameters that :func:`entropy_kl_projection` (and :func:`kl_projection`) map back to q.

    With them the entropy shift is zero (:math:`h = \beta \ge 0`) and the KL is zero, so both
    projections are the identity: this is the starting point of each update.

    Args:
        q_mean: ``[..., d]``.
        q_scale_tril: ``[..., d, d]`` Cholesky factor, or std ``[..., d]``.

    Returns:
        ``(mean_param, tril_param)``: a copy of ``q_mean``, and ``tril_param`` with
        :math:`\log A_{q,ii}` on its diagonal and q's off-diagonal entries below it (or
        :math:`\log\sigma_q` in the diagonal case).
    """
    diagonal = covariance_kind(q_mean, q_scale_tril)
    q_diag = q_scale_tril if diagonal else torch.diagonal(q_scale_tril, dim1=-2, dim2=-1)
    check_cholesky_diagonal("q_scale_tril", q_diag)
    if diagonal:
        return q_mean.clone(), q_scale_tril.log()
    return q_mean.clone(), torch.tril(q_scale_tril, -1) + torch.diag_embed(q_diag.log())
