r"""The KL trust region of Sec. 3 for Gaussians: closed form and exact-boundary variant.

Let $\pi = \mathcal N(\mu, \Sigma)$, $q = \mathcal N(\mu_q, \Sigma_q)$ and
$\mathrm{KL}(\pi\|q) = m + r + e$ (mean, rotation and entropy parts, see
[`gaussian`][projection_layers.gaussian]). If $\mathrm{KL} \le \epsilon$ the input is returned
unchanged. Otherwise

1. the covariance is interpolated, $\Sigma' = (1-\eta_2)\Sigma_q + \eta_2\Sigma$, which makes
   the rotation part exactly linear, $r' = \eta_2 r$;
2. the mean is interpolated, $\mu' = \mu_q + \eta_1(\mu-\mu_q)$, with
   $\eta_1 = \sqrt{t_1/m}$, $t_1 = \epsilon - e' - r'$, if $m > t_1$
   ($m' = \eta_1^2 m = t_1$, so the KL is then exactly $\epsilon$).

`entropy_kl_projection()` first applies Prop. 2 for $\mathcal H(\pi) \ge \mathcal H(q) -
\beta$ (Eq. 3, [`entropy`][projection_layers.entropy]) and takes the paper's share of the budget,
$\eta_2 = (\epsilon - \max(e, 0))/(m + r)$; `kl_projection()` (no entropy bound) takes
$\eta_2 = \epsilon/\mathrm{KL}$.

**Why the bound holds.** $-\log|\cdot|$ is convex, so $e(\Sigma') \le \eta_2\,
e(\Sigma)$, and $c(\Sigma) = r + e = \mathrm{KL}(\mathcal N(\mu_q,\Sigma)\|q)$ is convex in
$\eta_2$ with $c(0) = 0$, so $c(\Sigma') \le \eta_2\, c(\Sigma)$. Each rule picks
$\eta_2 \in (0, 1)$ so that $r' + e' \le \epsilon$; then $t_1 \ge 0$ and the mean
step brings the total to at most $\epsilon$. The entropy bound survives the interpolation:
$e(\Sigma') \le \eta_2\max(e, 0) \le \beta$.

**When the closed form lands inside.** If after step 1 the mean part is already small
($m \le t_1$) the mean is kept and $\mathrm{KL} = m + r' + e' < \epsilon$: the
interpolation is exact only for the rotation part ($e' < \eta_2 e$ unless
$\Sigma \propto \Sigma_q$), the slack the paper describes (the equation
$x + \log x = y$). Whenever the mean moves the KL is exactly $\epsilon$.

**The exact variant** (``exact=True``, beyond the paper) solves that equation. With
$\lambda_j$ the eigenvalues of $MM^T$, $M = A_q^{-1}A$
($\lambda_j = \sigma_j^2/\sigma_{q,j}^2$ for diagonal covariances), the covariance part after
the interpolation is

$$
c(\eta) = \tfrac12\sum_j\big[\eta(\lambda_j-1) - \log(1 + \eta(\lambda_j - 1))\big],
$$

convex and strictly increasing on [0, 1] ($c(0) = c'(0) = 0$,
$c'(\eta) = \frac\eta2\sum_j\frac{(\lambda_j-1)^2}{1+\eta(\lambda_j-1)} > 0$ unless
$\Sigma = \Sigma_q$), with $c(1) = r + e$. Where the closed form moves the mean it is
already on the boundary and is kept. Where it keeps the mean, $\eta^* \in [\eta_2, 1)$ with
$c(\eta^*) = \epsilon - m$ exists and is unique ($c(\eta_2) \le \epsilon - m <
c(1)$), so $\mathrm{KL}' = \epsilon$ for every active input; the entropy bound still holds,
and the map is continuous where the two cases meet.

The root: safeguarded Newton steps (`bracketed_newton()`) on
$\log\frac{c}{c(1) - c} = \log\frac{t}{c(1) - t}$, $t = \epsilon - m$, in $u =
\log\frac{\eta}{1-\eta}$, which is close to linear in u at both ends, from the larger of
$\eta_2$ and $\sqrt{4t/Q}$, $Q = \sum_j(e^{|\log\lambda_j|} - 1)^2$ (feasible,
since $c(\eta) \le \eta^2 Q/4$). For full covariances the $\lambda_j$ are the squared
singular values of M and the root is found in float64. The root is computed detached and followed by
one differentiable Newton correction, $\eta = \eta^* - (c(\eta^*; x) - (\epsilon -
m(x)))/c'(\eta^*)$ with $c'$ detached: its value is $\eta^*$ up to rounding and its
first derivatives are exactly those of the implicit function; second derivatives miss the curvature
of $\eta^*(x)$ (ProjectionPS, the user of this projection, is first order). Measured accuracy:
float64 KL within ~1e-12 relative of $\epsilon$, float32 within its rounding (~2e-4).

**Numerics.** The diagonal case runs in log-std space (``logaddexp``/``expm1``), so log-stds of
$\pm 20$ stay finite in float32. The full case gets the Cholesky factor of
$\Sigma' = A_q[(1-\eta_2)I + \eta_2 MM^T]A_q^T$ from a QR decomposition of
$[\sqrt{1-\eta_2}\,I;\ \sqrt{\eta_2}M^T]$, which never squares M (a Cholesky of
$MM^T$ would fail for ill-conditioned inputs). Both sides of every ``torch.where`` are
computed on safe operands, so inactive branches give zero, not NaN, gradients.

**Domain.** With u the dtype's unit roundoff (float32 or float64) and the slack
$\sqrt u\max(1, \epsilon)$ of `kl_feasible()`, every output satisfies the bounds up to that
slack for finite inputs with

* a diagonal q: any positive, finite $\sigma_q$ and any finite means. The mean part $m_q$ and
  the mean step are computed in float64 from the inputs cast first (the difference of two float32
  means is exact there, and $m_q$ of an offset of $10^{30}\sigma_q$ does not overflow), and the
  step is rounded towards $\mu_q$, so the rounded mean never adds to $m_q$, even where an ulp
  of $\mu_q$ is a tenth of $\sigma_q$;
* a full q: ``q_scale_tril`` lower-triangular with a positive diagonal, and both Skeel's
  condition number $\|\,|A_q^{-1}|\,|A_q|\,\|_\infty$ and
  $\|\,|A_q^{-1}|\,|\mu_q|\,\|_\infty$ at most $1/\sqrt u$ (2.9e3 in float32, 6.7e7 in
  float64): a solve with $A_q$ is off by about that many ulps, and an ulp of $\mu_q$ moves
  the whitened mean by the second number of ulps. Scaling the rows of $A_q$ changes neither;
  measured on random factors, the KL exceeds $\epsilon$ by more than the slack only from about
  ten times these limits on;
* for a full q, the log Cholesky diagonal after the entropy shift inside
  $[\log t, \log M]$ of the dtype, t the smallest normal and M the largest finite number
  ($[-87.3, 88.7]$ in float32), where ``exp`` gives a positive finite number.

With ``exact=True`` a diagonal row whose log-std gap $|\log\sigma_j - \log\sigma_{q,j}|$
exceeds $\log(M)/4$ (22 in float32, 177 in float64; $\lambda_j^2$ would overflow) keeps the
closed form, which is feasible but inside the boundary.

Outside it the layer raises ``ValueError`` naming the limit (in eager mode; the checks read the
data, so they are skipped under ``torch.func`` transforms, ``torch.compile`` and
`set_validate_args(False)`, where out-of-domain input is the caller's responsibility). A NaN in a
row gives NaN in that row's output and nothing else.

**The level-set variant** (`entropy_band_kl_projection()`, for step-size adaptation): a two-sided
entropy bound $\text{low} \le \mathcal H(q) - \mathcal H(\pi) \le \text{high}$ (an equality
when they meet) with the KL bound. The interpolation above raises the entropy
($\log|\cdot|$ is concave), which breaks an upper entropy bound, so there the covariance is
interpolated towards the rescaled q, $s^2\Sigma_q$ with $s = e^{-\Delta/d}$, and scaled back
onto the entropy level of the entropy step; on that level the KL is linear in
$\operatorname{tr}\Sigma$, so the same budget argument holds with $c_\Delta$ (`scale_kl()`,
the KL of the rescaling alone) in place of 0 and needs $c_\Delta < \epsilon$ at both ends of
the band.

The module holds one constraint family: the closed form of Sec. 3 (the step sizes $\eta_1$ of the
mean and $\eta_2$ of the covariance, then the interpolation), its exact-boundary variant, and the
checks of their inputs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from ._numerics import bracketed_newton, log_floor, logaddexp, newton_steps, on_rows
from .entropy import entropy_band_shift, entropy_loss_shift
from .gaussian import (
    cov_parts_log_std,
    kl_parts_log_std,
    mean_part,
    whitened_kl_parts,
    wide_dtype,
)
from .validation import (
    _can_inspect,
    as_bound,
    check_cholesky_diagonal,
    check_eps_beta,
    check_last_dim,
    check_log_std,
    check_positive,
    check_scale_tril,
    condition_limit,
    covariance_kind,
    resolution,
    rounding_slack,
)

Eta2Rule = Callable[[Tensor, Tensor, Tensor, Tensor, Tensor], Tensor]
"""``(m, r, e, eps, active) -> eta2``: the covariance's share of the KL budget."""


def _eta2_entropy_kl(m: Tensor, r: Tensor, e: Tensor, eps: Tensor, active: Tensor) -> Tensor:
    r"""Sec. 3: $t_2 = r\,\frac{\epsilon-\max(e,0)}{m+r}$, so
    $\eta_2 = t_2/r = \frac{\epsilon - \max(e, 0)}{m + r}$.

    With $e \le \beta < \epsilon$ (the entropy projection ran first) and
    $m + r + e > \epsilon$ this lies in (0, 1), and
    $r' + e' \le \eta_2(r + \max(e,0)) \le \epsilon$.
    """
    denom = torch.where(active, m + r, torch.ones_like(m))
    return torch.where(active, (eps - e.clamp_min(0)) / denom, torch.zeros_like(m))


def _eta2_kl(m: Tensor, r: Tensor, e: Tensor, eps: Tensor, active: Tensor) -> Tensor:
    r"""KL only: $\eta_2 = \epsilon/(m + c)$ with $c = r + e \ge 0$, so that
    $c(\Sigma') \le \eta_2 c = \epsilon\, c/(m+c)$ (convexity) and the mean keeps the rest."""
    denom = torch.where(active, m + r + e, torch.ones_like(m))
    return torch.where(active, eps / denom, torch.zeros_like(m))


def _shrink_mean(
    q_mean: Tensor, diff: Tensor, m_wide: Tensor, cov_kl: Tensor, eps: Tensor, move: Tensor
) -> Tensor:
    r"""Step 2: $\mu' = \mu_q + \eta_1(\mu - \mu_q)$ with $\eta_1 = \sqrt{t_1/m}$,
    $t_1 = \epsilon - (r' + e')$, where ``move``; the mean is kept elsewhere.

    ``diff`` $= \mu - \mu_q$ and ``m_wide`` $= m$ are in `wide_dtype()` (float64): the step
    is taken there and the result rounded towards $\mu_q$ (`_round_towards()`), so that no
    coordinate of $\mu' - \mu_q$ exceeds the step. For a diagonal q the mean part is then at
    most $\eta_1^2 m = t_1$ even where an ulp of $\mu_q$ is a sizeable share of
    $\sigma_q$; for a full q the domain check on $|A_q^{-1}||\mu_q|$ keeps it within the
    rounding slack.
    """
    wide = m_wide.dtype
    t1 = (eps - cov_kl).to(wide)
    m_safe = torch.where(move, m_wide, torch.ones_like(m_wide))
    ratio = (t1 / m_safe).clamp(torch.finfo(wide).tiny, 1.0)
    eta1 = torch.where(move, ratio.sqrt(), torch.ones_like(m_wide))
    step = eta1.unsqueeze(-1) * diff
    q_wide = q_mean.to(wide)
    moved = (q_wide + step).to(q_mean.dtype)
    return _round_towards(moved, q_mean, q_wide, step)


def _round_towards(value: Tensor, origin: Tensor, origin_wide: Tensor, step: Tensor) -> Tensor:
    """``value``, the rounding of ``origin + step``, moved one ulp towards ``origin`` in the
    coordinates where it overshoots ``step`` (compared in ``step``'s wider dtype, where the
    difference of two narrower numbers is exact); the nudge carries no gradient."""
    with torch.no_grad():
        over = (value.to(step.dtype) - origin_wide).abs() > step.abs()
        toward = torch.nextafter(value, origin.expand_as(value))
        nudge = torch.where(over, toward - value, torch.zeros_like(value))
    return value + nudge


def _interpolate_log_std(
    log_std: Tensor, q_log_std: Tensor, eta2: Tensor, active: Tensor
) -> Tensor:
    r"""Step 1 for diagonal covariances, in log-std space: $\log\sigma'$ with
    $\sigma'^2 = (1-\eta_2)\sigma_q^2 + \eta_2\sigma^2$ where ``active``, else ``log_std``.

    Relative to $\sigma_q^2$ with `logaddexp()`, on safe operands (eta2 = 1/2 in
    inactive rows), so log-std gaps of $\pm 40$ stay finite and inactive rows get zero
    gradients.
    """
    eta2_s = torch.where(active, eta2, torch.full_like(eta2, 0.5)).unsqueeze(-1)
    log_mix = logaddexp(torch.log1p(-eta2_s), eta2_s.log() + 2.0 * (log_std - q_log_std))
    return torch.where(active.unsqueeze(-1), q_log_std + 0.5 * log_mix, log_std)


def _chol_of_mixture(rel: Tensor, sqrt_gamma: Tensor, sqrt_eta: Tensor) -> Tensor:
    r"""Lower Cholesky factor of $\gamma I + \eta MM^T$ from the QR decomposition of
    $[\sqrt\gamma I;\ \sqrt\eta M^T]$ (positive diagonal), never forming $MM^T$."""
    d = rel.shape[-1]
    eye = torch.eye(d, dtype=rel.dtype, device=rel.device).expand_as(rel)
    stacked = torch.cat(
        [sqrt_gamma[..., None, None] * eye, sqrt_eta[..., None, None] * rel.transpose(-2, -1)],
        dim=-2,
    )
    upper = torch.linalg.qr(stacked, mode="reduced").R
    sign = torch.where(torch.diagonal(upper, dim1=-2, dim2=-1) < 0, -1.0, 1.0).to(rel.dtype)
    return (sign.unsqueeze(-1) * upper).transpose(-2, -1)


class _Eigen(NamedTuple):
    r"""Per-eigenvalue constants of $c(\eta)$: $\lambda_j$, $\lambda_j - 1$,
    $1/\lambda_j - 1$ (overflow-safe) and $c(1)$."""

    lam: Tensor
    w: Tensor
    w_inv: Tensor
    c1: Tensor


def _eigen(log_lam: Tensor, c1: Tensor) -> _Eigen:
    top = torch.finfo(log_lam.dtype).max
    return _Eigen(
        log_lam.exp().clamp_max(top),
        torch.expm1(log_lam).clamp_max(top),
        torch.expm1(-log_lam).clamp_max(top),
        torch.nan_to_num(c1, nan=top, posinf=top),
    )


def _cov_terms(log_eta: Tensor, log_gamma: Tensor, eig: _Eigen) -> tuple[Tensor, Tensor, Tensor]:
    r"""$c(\eta)$, $c(1) - c(\eta)$ and $dc/du$ (u: the logit of
    $\eta$), each accurate where it is small.

    With $x_j = \eta(\lambda_j - 1)$, $s_j = 1 + x_j = 1 - \eta + \eta\lambda_j$:
    $c = \frac12\sum_j[x_j - \log(1 + x_j)]$ (used for $\eta \le 1/2$, where
    $s_j \ge 1/2$), $c(1) - c = \frac12\sum_j[(1-\eta)(\lambda_j - 1) +
    \log(1 + (1-\eta)(1/\lambda_j - 1))]$ (used for $\eta > 1/2$; the other one is then the
    difference from $c(1)$, which is at least $c(1)/2$ by convexity), and
    $dc/du = \eta(1-\eta)c'(\eta) = \frac{1-\eta}2\sum_j x_j^2/s_j$.
    """
    eta, gamma = log_eta.exp().unsqueeze(-1), log_gamma.exp().unsqueeze(-1)
    x = eta * eig.w
    s = gamma + eta * eig.lam
    slope = 0.5 * gamma.squeeze(-1) * (x.square() / s).sum(-1)
    # one log1p for the small one of the two, selected with a 0/1 float mask (exact, finite
    # operands; cheaper than torch.where on CPU): low rows x - log1p(x), others
    # (1 - eta) w + log1p((1 - eta) w_inv)
    low = (log_eta <= -math.log(2.0)).to(x.dtype).unsqueeze(-1)
    high = 1.0 - low
    arg = torch.addcmul(low * x, high, gamma * eig.w_inv)
    lin = torch.addcmul(low * x, high, gamma * eig.w)
    small = 0.5 * torch.addcmul(lin, high - low, torch.log1p(arg)).sum(-1)
    low, high = low.squeeze(-1), high.squeeze(-1)
    big = eig.c1 - small
    return low * small + high * big, low * big + high * small, slope


def _cov_root(
    log_lam: Tensor, c1: Tensor, target: Tensor, eta_lo: Tensor, inside: Tensor
) -> tuple[Tensor, Tensor]:
    r"""Root $\eta^*\in[\eta_{lo}, 1)$ of $c(\eta) = t$ where ``inside``. No autograd.

    Newton in $u = \log\frac{\eta}{1-\eta}$ on
    $\log\frac{c}{c(1) - c} = \log\frac{t}{c(1) - t}$, which is close to linear in u at
    both ends ($c \approx c''(0)\eta^2/2$ near 0; $c(1) - c \approx c'(1)(1-\eta)$).
    The lower end is the larger of $\eta_{lo}$ and $\sqrt{4t/Q}$,
    $Q = \sum_j (e^{|\log\lambda_j|} - 1)^2$, since $x - \log(1+x) \le
    x^2/(2\min(1, 1+x)^2)$ gives $c(\eta) \le \eta^2 Q/4$.

    Args:
        log_lam: $\log\lambda_j$ ``[..., d]``.
        c1: $c(1) = r + e$.
        target: t, with $c(\eta_{lo}) \le t < c(1)$ where ``inside``.
        eta_lo: the closed-form $\eta_p$.
        inside: rows to solve; the others get $\eta_{lo}$.

    Returns:
        ``(log_eta, log_gamma)``: $\log\eta^*$ and $\log(1-\eta^*)$.
    """
    tiny = torch.finfo(log_lam.dtype).tiny
    big = -log_floor(log_lam.dtype)
    eta_lo = eta_lo.clamp(tiny, 1.0)
    u_p = eta_lo.log() - (1.0 - eta_lo).clamp_min(tiny).log()
    q = torch.expm1(log_lam.abs()).square().sum(-1)
    log_eta2 = (0.5 * ((4.0 * target).clamp_min(tiny).log() - q.log())).clamp_max(-math.log(2.0))
    u_2 = log_eta2 - torch.log1p(-log_eta2.exp())
    lo = torch.maximum(u_p, u_2).clamp(-big, big)
    steps = newton_steps("gaussian", log_lam.dtype)

    def solve(log_lam: Tensor, c1: Tensor, target: Tensor, lo: Tensor) -> Tensor:
        eig = _eigen(log_lam, c1)
        log_ratio = target.clamp_min(tiny).log() - (c1 - target).clamp_min(tiny).log()

        def fn(u: Tensor) -> tuple[Tensor, Tensor]:
            log_eta = F.logsigmoid(u)
            c, rest, slope = _cov_terms(log_eta, log_eta - u, eig)
            c, rest = c.clamp_min(tiny), rest.clamp_min(tiny)
            return c.log() - rest.log() - log_ratio, slope * (1.0 / c + 1.0 / rest)

        return bracketed_newton(fn, lo, torch.full_like(lo, big), steps)

    u = on_rows(inside, lo, solve, log_lam, c1, target, lo)
    return F.logsigmoid(u), F.logsigmoid(-u)


def _cov_correction(
    log_eta: Tensor, log_gamma: Tensor, log_lam: Tensor, inside: Tensor
) -> tuple[Tensor, Tensor]:
    r"""At $\eta$: $\partial\log s_j/\partial\eta = (\lambda_j - 1)/s_j$ and
    $c'(\eta)$ (1 where not ``inside``, or not positive). No autograd."""
    eta = log_eta.exp().unsqueeze(-1)
    a = torch.exp(log_eta.unsqueeze(-1) + log_lam)
    s = a + log_gamma.exp().unsqueeze(-1)
    dlog = (a - eta) / (eta * s)
    dc = 0.5 * ((a - eta) * dlog).sum(-1)
    return dlog, torch.where(inside & (dc > 0), dc, torch.ones_like(dc))


def _safe_delta(delta: Tensor, log_eta: Tensor, log_gamma: Tensor, inside: Tensor) -> Tensor:
    r"""The Newton correction where ``inside`` and small, $|\delta| \le 10^{-3}\eta(1-\eta)$
    (a converged root gives rounding-level values); 0 elsewhere, so that an unconverged root
    (which the fixed step count does not produce on the tested range) is never extrapolated."""
    with torch.no_grad():
        scale = 1e-3 * torch.exp(log_eta + log_gamma)
    return torch.where(inside & (delta.abs() <= scale), delta, torch.zeros_like(delta))


def _corrected_log_std(
    rho: Tensor,
    q_log_std: Tensor,
    target: Tensor,
    log_eta: Tensor,
    log_gamma: Tensor,
    dlog: Tensor,
    dc: Tensor,
    inside: Tensor,
) -> Tensor:
    r"""The exact log-std at the detached root $(\log\eta^*, \log(1-\eta^*))$, with one
    differentiable Newton correction (value ~0, exact first derivative; ``dlog, dc`` from
    `_cov_correction()`). Differentiable through ``rho`` (the log-std gap) and ``target``."""
    a = torch.exp(log_eta.unsqueeze(-1) + 2.0 * rho)
    log_s = (a + log_gamma.exp().unsqueeze(-1)).log()
    c_star = 0.5 * (a - log_eta.exp().unsqueeze(-1) - log_s).sum(-1)
    delta = _safe_delta(-(c_star - target) / dc, log_eta, log_gamma, inside)
    return q_log_std + 0.5 * (log_s + delta.unsqueeze(-1) * dlog)


def _dampen_diag(
    mean: Tensor,
    log_std: Tensor,
    q_mean: Tensor,
    q_log_std: Tensor,
    eps: Tensor,
    eta2_rule: Eta2Rule,
    exact: bool,
) -> tuple[Tensor, Tensor]:
    r"""The KL step for diagonal Gaussians (after the entropy step); returns ``(mean, std)``.

    The closed form of ``eta2_rule``; with ``exact``, where it keeps the mean, the interpolation
    $\eta^*$ with $c(\eta^*) = \epsilon - m$, $\lambda_j =
    \sigma_j^2/\sigma_{q,j}^2$ (see the module docstring).
    """
    wide = wide_dtype(mean.dtype)
    diff = mean.to(wide) - q_mean.to(wide)
    m_wide = mean_part(diff * torch.exp(-q_log_std.to(wide)))
    m = m_wide.to(log_std.dtype)
    r, e = cov_parts_log_std(log_std, q_log_std)
    active = (m + r + e) > eps
    eta2 = eta2_rule(m, r, e, eps, active).clamp(0.0, 1.0)
    new_log_std = _interpolate_log_std(log_std, q_log_std, eta2, active)
    r2, e2 = cov_parts_log_std(new_log_std, q_log_std)
    cov_kl = r2 + e2
    move = active & (m > eps - cov_kl)
    if exact:
        rho, target = log_std - q_log_std, eps - m
        # the root needs lambda_j = exp(2 rho_j) and its square finite; beyond that (log-std
        # gaps over 22 in float32) the closed form, which is feasible, is kept
        resolved = rho.detach().abs().amax(-1) <= 0.25 * math.log(torch.finfo(rho.dtype).max)
        inside = active & ~move & resolved
        with torch.no_grad():
            log_lam = 2.0 * rho
            log_eta, log_gamma = _cov_root(log_lam, r + e, target, eta2, inside)
            dlog, dc = _cov_correction(log_eta, log_gamma, log_lam, inside)
        exact_log_std = _corrected_log_std(
            rho, q_log_std, target, log_eta, log_gamma, dlog, dc, inside
        )
        new_log_std = torch.where(inside.unsqueeze(-1), exact_log_std, new_log_std)
    return _shrink_mean(q_mean, diff, m_wide, cov_kl, eps, move), new_log_std.exp()


def _dampen_full(
    mean: Tensor,
    scale_tril: Tensor,
    log_diag: Tensor,
    q_mean: Tensor,
    q_scale_tril: Tensor,
    eps: Tensor,
    eta2_rule: Eta2Rule,
    exact: bool,
) -> tuple[Tensor, Tensor]:
    r"""The KL step for full covariances; returns ``(mean, scale_tril)``.

    With ``exact``, $\lambda_j = \sigma_j(M)^2$ (singular values of $M = A_q^{-1}A$,
    without autograd, in float64) for the root, and the correction of the Cholesky factor L of
    $(1-\eta)I + \eta MM^T$ uses $\partial L/\partial\eta =
    L\,\Phi(L^{-1}(MM^T - I)L^{-T})$ ($\Phi$: strictly lower triangle plus half the
    diagonal), from two triangular solves.
    """
    d = mean.shape[-1]
    batch, q_tril, rel, m_wide, r, e = whitened_kl_parts(
        mean, scale_tril, log_diag, q_mean, q_scale_tril
    )
    m = m_wide.to(r.dtype)
    active = (m + r + e) > eps
    eta2 = eta2_rule(m, r, e, eps, active).clamp(0.0, 1.0)
    # safe operand: sqrt'(0) is infinite, and 0 * inf poisons the gradient of inactive elements
    eta2_s = torch.where(active, eta2, torch.full_like(eta2, 0.5))
    sqrt_eta, sqrt_gamma = torch.sqrt(eta2_s), torch.sqrt(1.0 - eta2_s)
    target = eps - m
    inside = torch.zeros_like(active)
    if exact:
        with torch.no_grad():
            # the root in float64 (also for float32 inputs): sigma_min(M) has an absolute error
            # of ~eps * sigma_max, which float32 cannot afford for ill-conditioned M
            wide = torch.promote_types(mean.dtype, torch.float64)
            rel64, c1, t64, eta64 = (t.detach().to(wide) for t in (rel, r + e, target, eta2_s))
            # NaN rows (NaN in, NaN out: they are not active) must not make the SVD fail
            rel64 = torch.nan_to_num(rel64, nan=0.0)
            log_lam = 2.0 * torch.linalg.svdvals(rel64).clamp_min(torch.finfo(wide).tiny).log()
            c_p, _, _ = _cov_terms(eta64.log(), torch.log1p(-eta64), _eigen(log_lam, c1))
            inside = active & (c_p <= t64)
            log_eta, log_gamma = _cov_root(log_lam, c1, t64, eta2.detach().to(wide), inside)
            _, dc = _cov_correction(log_eta, log_gamma, log_lam, inside)
            log_eta, log_gamma, dc = (t.to(mean.dtype) for t in (log_eta, log_gamma, dc))
        sqrt_eta = torch.where(inside, torch.exp(0.5 * log_eta), sqrt_eta)
        sqrt_gamma = torch.where(inside, torch.exp(0.5 * log_gamma), sqrt_gamma)
    inner = _chol_of_mixture(rel, sqrt_gamma, sqrt_eta)
    cov_kl = 0.5 * (inner.square().sum((-2, -1)) - d)
    cov_kl = cov_kl - torch.diagonal(inner, dim1=-2, dim2=-1).abs().log().sum(-1)
    if exact:
        with torch.no_grad():
            low = inner.detach()
            x = torch.linalg.solve_triangular(low, rel.detach(), upper=False)
            eye = torch.eye(d, dtype=mean.dtype, device=mean.device).expand_as(low)
            y = torch.linalg.solve_triangular(low, eye, upper=False)
            sym = x @ x.transpose(-2, -1) - y @ y.transpose(-2, -1)
            phi = torch.tril(sym, -1) + 0.5 * torch.diag_embed(
                torch.diagonal(sym, dim1=-2, dim2=-1)
            )
            dl_deta = torch.where(inside[..., None, None], low @ phi, torch.zeros_like(low))
        delta = _safe_delta(-(cov_kl - target) / dc, log_eta, log_gamma, inside)
        inner = inner + delta[..., None, None] * dl_deta
    new_tril = torch.where(active[..., None, None], q_tril @ inner, scale_tril.expand(*batch, d, d))
    move = active & ~inside & (m > eps - cov_kl)
    diff = (mean.to(m_wide.dtype) - q_mean.to(m_wide.dtype)).expand(*batch, d)
    new_mean = _shrink_mean(q_mean, diff, m_wide, cov_kl, eps, move)
    return new_mean, new_tril


_Q_STD = "q_scale_tril (q's std)"  # the name in errors about a diagonal q


def _check_inputs(
    mean_param: Tensor, tril_param: Tensor, q_mean: Tensor, q_scale_tril: Tensor
) -> bool:
    """Check the shapes and q's Cholesky diagonal (or std); True for a diagonal Gaussian."""
    diagonal = covariance_kind(q_mean, q_scale_tril)
    d = q_mean.shape[-1]
    check_last_dim("mean_param", mean_param, d)
    check_last_dim("tril_param", tril_param, d, trailing=1 if diagonal else 2)
    if diagonal:
        check_cholesky_diagonal(_Q_STD, q_scale_tril)
    else:
        check_scale_tril("q_scale_tril", q_scale_tril, q_mean)
    return diagonal


def _project(
    mean_param: Tensor,
    tril_param: Tensor,
    q_mean: Tensor,
    q_scale_tril: Tensor,
    eps: Tensor,
    beta: Tensor | None,
    exact: bool,
) -> tuple[Tensor, Tensor]:
    """Prop. 2 for Eq. 3 (unless ``beta`` is None), then the KL step, for either covariance."""
    rule = _eta2_kl if beta is None else _eta2_entropy_kl
    if covariance_kind(q_mean, q_scale_tril):
        q_log_std = q_scale_tril.log()
        log_std = tril_param
        if beta is not None:
            log_std = tril_param + entropy_loss_shift(tril_param, q_log_std, beta).unsqueeze(-1)
        return _dampen_diag(mean_param, log_std, q_mean, q_log_std, eps, rule, exact)
    lam = torch.diagonal(tril_param, dim1=-2, dim2=-1)
    log_diag = lam
    if beta is not None:
        q_log_diag = torch.diagonal(q_scale_tril, dim1=-2, dim2=-1).log()
        log_diag = lam + entropy_loss_shift(lam, q_log_diag, beta).unsqueeze(-1)
    check_log_std("tril_param", log_diag)
    scale_tril = torch.tril(tril_param, -1) + torch.diag_embed(log_diag.exp())
    return _dampen_full(mean_param, scale_tril, log_diag, q_mean, q_scale_tril, eps, rule, exact)


def kl_step_diag(
    mean: Tensor,
    log_std: Tensor,
    q_mean: Tensor,
    q_log_std: Tensor,
    eps: Tensor,
    paper_rule: bool | Tensor = True,
    exact: bool = False,
) -> tuple[Tensor, Tensor]:
    r"""The KL step of Sec. 3 alone, for diagonal Gaussians in log-std form: the covariance is
    interpolated towards q's with the share $\eta_2$ of the budget, then the mean is shrunk
    towards $\mu_q$ with $\eta_1$, so that $\mathrm{KL}(\pi\|q) \le \epsilon$.

    It is what `entropy_kl_projection()` (``paper_rule=True``) and `kl_projection()`
    (``paper_rule=False``) do after their entropy step, for a caller that ran its own entropy
    step and checked q once (e.g. once per policy iteration): it checks nothing itself.

    Args:
        mean: ``[..., d]`` the mean after the entropy step.
        log_std: ``[..., d]`` its log-std.
        q_mean: ``[..., d]``.
        q_log_std: ``[..., d]``, finite (q's std checked positive by the caller).
        eps: the KL bound, a tensor broadcastable to the batch shape.
        paper_rule: $\eta_2 = (\epsilon - \max(e, 0))/(m + r)$, valid where
            $\mathcal H(q) - \mathcal H(\pi) \le \beta < \epsilon$ holds in every state (the
            entropy step ran with such a bound); else $\eta_2 = \epsilon/\mathrm{KL}$. A bool
            tensor broadcastable to the batch shape picks the rule row by row.
        exact: put the result on the boundary where it keeps the mean (as the projections'
            ``exact``).

    Returns:
        ``(mean, std)`` of the projected Gaussian.
    """
    if isinstance(paper_rule, Tensor):
        rows = paper_rule

        def rule(m: Tensor, r: Tensor, e: Tensor, eps: Tensor, active: Tensor) -> Tensor:
            paper = _eta2_entropy_kl(m, r, e, eps, active & rows)
            return torch.where(rows, paper, _eta2_kl(m, r, e, eps, active & ~rows))
    else:
        rule = _eta2_entropy_kl if paper_rule else _eta2_kl
    return _dampen_diag(mean, log_std, q_mean, q_log_std, eps, rule, exact)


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

    Returns $\pi$ with $\mathrm{KL}(\pi\|q) \le \epsilon$ (Eq. 2) and
    $\mathcal H(q) - \mathcal H(\pi) \le \beta$ (Eq. 3) for every batch element; inputs that
    already satisfy both come back unchanged. See the module docstring for why the bounds hold
    and when the result lies strictly inside them.

    Args:
        mean_param: unconstrained mean ``[..., d]``.
        tril_param: ``[..., d, d]`` (diagonal: $\lambda$, the log Cholesky diagonal before
            projection; strictly lower part: off-diagonal entries; upper part ignored), or
            $\lambda$ ``[..., d]`` for diagonal covariances.
        q_mean: mean of q ``[..., d]``.
        q_scale_tril: Cholesky factor of q ``[..., d, d]``, or q's std ``[..., d]`` (diagonal case).
        eps: KL bound, > 0.
        beta: entropy-loss bound, in [0, eps).
        exact: if True, land on $\mathrm{KL} = \epsilon$ whenever the KL bound is active
            (where the closed form keeps the mean, the covariance interpolation solves
            $r_q + e_q = \epsilon - m_q$).

    Returns:
        ``(mean, scale_tril)``, or ``(mean, std)`` in the diagonal case.

    Raises:
        ValueError: on eps <= 0, beta < 0, beta >= eps, mismatched shapes, a non-positive
            diagonal in ``q_scale_tril``, a ``q_scale_tril`` that is not lower-triangular, or
            input outside the domain of the module docstring (conditioning of ``q_scale_tril``
            or ``q_mean`` beyond $1/\sqrt u$ of the dtype, a log Cholesky diagonal whose
            ``exp`` is not a positive finite number).
    """
    check_eps_beta(eps, beta)
    _check_inputs(mean_param, tril_param, q_mean, q_scale_tril)
    eps_t, beta_t = as_bound(eps, q_mean), as_bound(beta, q_mean)
    return _project(mean_param, tril_param, q_mean, q_scale_tril, eps_t, beta_t, exact)


def scale_kl(entropy_loss: float | Tensor, d: int) -> float | Tensor:
    r"""$c_\Delta = \mathrm{KL}(\mathcal N(\mu_q, s^2\Sigma_q)\|q)
    = \tfrac d2(s^2 - 1) + \Delta$ with $s = e^{-\Delta/d}$: the KL of the pure rescaling of
    q that changes its entropy by $-\Delta$ (``entropy_loss`` $\Delta = \mathcal H(q) -
    \mathcal H(\pi)$), the least KL of any Gaussian with that entropy (AM-GM on the eigenvalues
    of $\Sigma_q^{-1}\Sigma$). Convex in $\Delta$, 0 at 0, $\approx\Delta^2/d$ near it."""
    if isinstance(entropy_loss, Tensor):
        return 0.5 * d * torch.expm1(-2.0 * entropy_loss / d) + entropy_loss
    return 0.5 * d * math.expm1(-2.0 * entropy_loss / d) + entropy_loss


def entropy_change_limits(kl: float, d: int) -> tuple[float, float]:
    r"""The entropy losses $\Delta_- < 0 < \Delta_+$ at which `scale_kl()` equals ``kl``: the
    widest entropy change that a Gaussian within $\mathrm{KL} \le$ ``kl`` of q can have.

    The KL step of `entropy_band_kl_projection()` needs $c_\Delta < \epsilon$ at both ends
    of its band; a band inside $[\Delta_-, \Delta_+]$ of ``kl`` equal to $\kappa\epsilon$,
    $\kappa < 1$, leaves $(1-\kappa)\epsilon$ for the mean and the shape.

    Args:
        kl: the KL budget, ``(0, inf)``.
        d: the dimension, ``>= 1``.

    Returns:
        ``(Delta_minus, Delta_plus)`` (bisection to float64 rounding).
    """
    check_positive("kl", kl)
    if isinstance(d, bool) or not isinstance(d, int) or d < 1:
        raise ValueError(f"d must be an int >= 1, got {d!r}")

    def root(lo: float, hi: float) -> float:  # scale_kl - kl changes sign on [lo, hi]
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if (scale_kl(mid, d) > kl) == (scale_kl(lo, d) > kl):
                lo = mid
            else:
                hi = mid
        return lo if scale_kl(lo, d) <= kl else hi

    # the loss side grows linearly (c ~ Delta for large Delta), the gain side exponentially
    return root(-(kl + 1.0) * d, 0.0), root(0.0, 2.0 * kl + d)


def _dampen_level_set(
    mean: Tensor,
    scale_tril: Tensor,
    log_diag: Tensor,
    q_mean: Tensor,
    q_scale_tril: Tensor,
    eps: Tensor,
) -> tuple[Tensor, Tensor]:
    r"""The KL step that keeps the entropy (full covariances); returns ``(mean, scale_tril)``.

    In q's whitened coordinates, with $M = A_q^{-1}A$ and the entropy loss $\Delta = e$ of
    the input, the covariance is interpolated towards the rescaled q,
    $\Sigma' = (1-\eta)s^2I + \eta MM^T$ ($s = e^{-\Delta/d}$, the least-KL covariance of
    entropy loss $\Delta$), then scaled back onto the entropy level, $\Sigma'' = c^2\Sigma'$
    with $c^{2d}|\Sigma'| = s^{2d}$ ($c \le 1$: $\log|\cdot|$ is concave). On the level
    set $\mathrm{KL} = m + \tfrac12(\operatorname{tr}\Sigma - d) + \Delta$ is linear in
    $\operatorname{tr}\Sigma$, so $r'' + e'' \le (1-\eta)c_\Delta + \eta(r + e)$
    (`scale_kl()` $c_\Delta$). The paper's share of the budget, with the shape part
    $\tilde r = r + e - c_\Delta \ge 0$ in place of r, is
    $\eta = (\epsilon - c_\Delta)/(m + \tilde r)$; then $t_1 = \epsilon - r'' - e'' \ge
    \eta m \ge 0$ and the mean step of `_shrink_mean()` ends at $\mathrm{KL} \le
    \epsilon$. Needs $c_\Delta < \epsilon$.
    """
    d = mean.shape[-1]
    batch, q_tril, rel, m_wide, r, e = whitened_kl_parts(
        mean, scale_tril, log_diag, q_mean, q_scale_tril
    )
    m = m_wide.to(r.dtype)
    c_ref = scale_kl(e, d)
    active = (m + r + e) > eps
    denom = torch.where(active, m + r + e - c_ref, torch.ones_like(m))
    eta = torch.where(active, (eps - c_ref) / denom, torch.full_like(m, 0.5)).clamp(0.0, 1.0)
    log_s = -e / d
    sqrt_gamma = torch.exp(log_s) * torch.sqrt(1.0 - eta)
    inner = _chol_of_mixture(rel, sqrt_gamma, torch.sqrt(eta))
    log_inner = torch.diagonal(inner, dim1=-2, dim2=-1).abs().log()
    # back onto the entropy level: sum_i log inner_ii = -e = d log s
    shrink = log_s - log_inner.mean(-1)
    inner = inner * torch.exp(shrink)[..., None, None]
    cov_kl = 0.5 * (inner.square().sum((-2, -1)) - d) + e
    new_tril = torch.where(active[..., None, None], q_tril @ inner, scale_tril.expand(*batch, d, d))
    move = active & (m > eps - cov_kl)
    diff = (mean.to(m_wide.dtype) - q_mean.to(m_wide.dtype)).expand(*batch, d)
    return _shrink_mean(q_mean, diff, m_wide, cov_kl, eps, move), new_tril


def entropy_band_kl_projection(
    mean_param: Tensor,
    tril_param: Tensor,
    q_mean: Tensor,
    q_scale_tril: Tensor,
    eps: float | Tensor,
    low: float | Tensor,
    high: float | Tensor,
) -> tuple[Tensor, Tensor]:
    r"""KL bound and a two-sided entropy bound: $\mathrm{KL}(\pi\|q) \le \epsilon$ (Eq. 2)
    and $\text{low} \le \mathcal H(q) - \mathcal H(\pi) \le \text{high}$ (Eq. 3 from both
    sides; ``low == high`` is an entropy equality, Prop. 1), full covariances.

    The two-sided form of Prop. 2 (`entropy_shift()` with ``max_entropy``) puts the entropy
    loss $\Delta$ into the band, then the KL step moves within the entropy level set
    (`_dampen_level_set()`): the covariance is interpolated towards the rescaled q
    $s^2\Sigma_q$, $s = e^{-\Delta/d}$, instead of q, and rescaled back onto the level, so
    the entropy of the output is exactly that of the entropy step (the closed form of Sec. 3
    interpolates towards q, which keeps only the lower bound). This is the constraint set of
    the step-size-adapted search ([`ProjectionPS`][rl.search.ProjectionPS] and
    [`MORE`][rl.search.MORE] with ``step_size="csa"``). Inputs inside both bounds come back
    unchanged.

    Args:
        mean_param: unconstrained mean ``[..., d]``.
        tril_param: ``[..., d, d]`` as in `entropy_kl_projection()`.
        q_mean: ``[..., d]``.
        q_scale_tril: q's Cholesky factor ``[..., d, d]`` (a diagonal q, ``[..., d]``, is not
            supported).
        eps: the KL bound, > 0.
        low: the least entropy loss (negative: an entropy gain), finite.
        high: the largest entropy loss, ``>= low``; `scale_kl()` must be below eps at both
            ends (see `entropy_change_limits()`).

    Returns:
        ``(mean, scale_tril)``.

    Raises:
        ValueError: on eps <= 0, low > high, a band end whose rescaling alone costs a KL of eps
            or more, a diagonal q, and as `entropy_kl_projection()`.
    """
    check_positive("eps", eps)
    if covariance_kind(q_mean, q_scale_tril):
        raise ValueError(
            "q_scale_tril must be a Cholesky factor [..., d, d]: the entropy band is not "
            "implemented for a diagonal q"
        )
    _check_inputs(mean_param, tril_param, q_mean, q_scale_tril)
    d = q_mean.shape[-1]
    eps_t, low_t, high_t = (as_bound(v, q_mean) for v in (eps, low, high))
    if _can_inspect(low_t) and _can_inspect(high_t):
        if not bool((torch.isfinite(low_t) & torch.isfinite(high_t)).all()):
            raise ValueError(f"low and high must be finite, got low={low}, high={high}")
        if not bool((low_t <= high_t).all()):
            raise ValueError(f"low must be <= high, got low={low}, high={high}")
        worst = torch.maximum(scale_kl(low_t, d), scale_kl(high_t, d))
        if not bool((worst < eps_t).all()):
            lo, hi = entropy_change_limits(float(eps_t.min()), d)
            raise ValueError(
                f"low and high must lie in the entropy losses ({lo:.6g}, {hi:.6g}) whose "
                f"rescaling of q alone costs a KL below eps = {eps} at d = {d}, got low={low}, "
                f"high={high}"
            )
    lam = torch.diagonal(tril_param, dim1=-2, dim2=-1)
    q_log_diag = torch.diagonal(q_scale_tril, dim1=-2, dim2=-1).log()
    log_diag = lam + entropy_band_shift(lam, q_log_diag, low_t, high_t).unsqueeze(-1)
    check_log_std("tril_param", log_diag)
    scale_tril = torch.tril(tril_param, -1) + torch.diag_embed(log_diag.exp())
    return _dampen_level_set(mean_param, scale_tril, log_diag, q_mean, q_scale_tril, eps_t)


def kl_projection(
    mean_param: Tensor,
    tril_param: Tensor,
    q_mean: Tensor,
    q_scale_tril: Tensor,
    eps: float | Tensor,
    exact: bool = False,
) -> tuple[Tensor, Tensor]:
    r"""KL bound only: $\mathrm{KL}(\pi\|q) \le \epsilon$, no entropy bound.

    The parameters map to a Gaussian by $A_{ii} = \exp(\lambda_i)$ (no entropy shift), then
    the covariance and mean are dampened as in Sec. 3, with the covariance's share of the budget
    $\eta_2 = \epsilon/\mathrm{KL}$ (the paper's rule needs $e \le \beta < \epsilon$,
    which does not hold without an entropy bound).

    Args and returns as `entropy_kl_projection()`, without ``beta`` (``exact`` likewise).
    """
    check_positive("eps", eps)
    _check_inputs(mean_param, tril_param, q_mean, q_scale_tril)
    eps_t = as_bound(eps, q_mean)
    return _project(mean_param, tril_param, q_mean, q_scale_tril, eps_t, None, exact)


def entropy_kl_inverse(q_mean: Tensor, q_scale_tril: Tensor) -> tuple[Tensor, Tensor]:
    r"""Parameters that `entropy_kl_projection()` (and `kl_projection()`) map back to q.

    With them the entropy shift is zero ($h = \beta \ge 0$) and the KL is zero, so both
    projections are the identity: this is the starting point of each update.

    Args:
        q_mean: ``[..., d]``.
        q_scale_tril: ``[..., d, d]`` Cholesky factor, or std ``[..., d]``.

    Returns:
        ``(mean_param, tril_param)``: a copy of ``q_mean``, and ``tril_param`` with
        $\log A_{q,ii}$ on its diagonal and q's off-diagonal entries below it (or
        $\log\sigma_q$ in the diagonal case).
    """
    diagonal = covariance_kind(q_mean, q_scale_tril)
    q_diag = q_scale_tril if diagonal else torch.diagonal(q_scale_tril, dim1=-2, dim2=-1)
    if diagonal:
        check_cholesky_diagonal(_Q_STD, q_diag)
        return q_mean.clone(), q_scale_tril.log()
    check_scale_tril("q_scale_tril", q_scale_tril, conditioning=False)
    return q_mean.clone(), torch.tril(q_scale_tril, -1) + torch.diag_embed(q_diag.log())


def kl_feasible(
    mean: Tensor,
    scale_tril: Tensor,
    q_mean: Tensor,
    q_scale_tril: Tensor,
    eps: float | Tensor,
    beta: float | Tensor | None = None,
    atol: float | None = None,
) -> Tensor:
    r"""Whether $\mathrm{KL}(\pi\|q) \le \epsilon$ (Eq. 2) and, if ``beta`` is given,
    $\mathcal H(q) - \mathcal H(\pi) \le \beta$ (Eq. 3) hold up to rounding.

    Conservative: the parts are computed in float64 from the given tensors, and the slack is the
    rounding of the inputs' dtype. False where the answer cannot be certified: a NaN anywhere in a
    row, a factor that is not lower-triangular, or $\kappa(A_q)$ beyond the float64 limit
    (`condition_limit()`), where not even float64 resolves the KL.

    Args:
        mean: mean of pi ``[..., d]``.
        scale_tril: its Cholesky factor ``[..., d, d]``, or its std ``[..., d]`` when
            ``q_scale_tril`` is q's std.
        q_mean: mean of q ``[..., d]``.
        q_scale_tril: Cholesky factor of q, or its std.
        eps: the KL bound.
        beta: the entropy-loss bound, or None for the KL bound alone.
        atol: allowed slack; default `rounding_slack()` of
            each bound.

    Returns:
        A bool tensor of the broadcast batch shape.
    """
    wide = wide_dtype(mean.dtype)
    args = [t.to(wide) for t in (mean, scale_tril, q_mean, q_scale_tril)]
    if covariance_kind(q_mean, q_scale_tril):
        m, r, e = kl_parts_log_std(args[0], args[1].log(), args[2], args[3].log())
        trusted = torch.ones_like(m, dtype=torch.bool)
    else:
        log_diag = torch.diagonal(args[1], dim1=-2, dim2=-1).log()
        batch, q_tril, _, m, r, e = whitened_kl_parts(*args[:2], log_diag, *args[2:])
        lower = (torch.triu(args[1], 1) == 0).all((-2, -1)) & (torch.triu(q_tril, 1) == 0).all(
            (-2, -1)
        )
        trusted = lower & (resolution(q_tril)[0] <= condition_limit(wide))
    eps_t = as_bound(eps, m)
    slack = rounding_slack(mean, eps_t, atol)  # the rounding of the output's dtype
    ok = trusted & (m + r + e <= eps_t + slack)
    if beta is not None:
        beta_t = as_bound(beta, e)
        ok = ok & (e <= beta_t + rounding_slack(mean, beta_t, atol))
    return ok
