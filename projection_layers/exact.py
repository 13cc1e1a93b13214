r"""Exact-boundary variants of the soft-max (Sec. 6) and KL (Sec. 3) projections, beyond the paper.

Both closed forms of the paper land strictly inside the constraint set in some cases. With
``exact=True`` the layers land on the boundary whenever the bound is active, by solving one scalar
equation per distribution. Feasible inputs are returned unchanged, as with the closed forms.

Soft-max. For :math:`r = \operatorname{softmax}(z)` with :math:`\mathcal H(r) < \beta \le \log n`
let :math:`p(\alpha) = \alpha r + (1-\alpha)u`. :math:`\phi(\alpha) = \mathcal H(p(\alpha))` is
concave (:math:`\mathcal H` is concave and :math:`p` affine), :math:`\phi(0) = \log n` is its
maximum, so :math:`\phi'(0) = 0` and :math:`\phi` decreases on [0, 1], strictly unless r = u:
:math:`\phi''(\alpha) = -\sum_i (r_i - 1/n)^2/p_i < 0`. Hence :math:`\phi(\alpha) = \beta` has
exactly one root in :math:`[\alpha_{cf}, 1)`, where :math:`\alpha_{cf}` is the closed form of
Sec. 6 (:math:`\phi(\alpha_{cf}) \ge \beta`) and :math:`\phi(1) = \mathcal H(r) < \beta`.

Gaussian. With :math:`M = A_q^{-1}A` and :math:`\lambda_j` the eigenvalues of :math:`MM^T`
(:math:`\lambda_j = \sigma_j^2/\sigma_{q,j}^2` for diagonal covariances), the covariance part of the
KL after :math:`\Sigma' = (1-\eta)\Sigma_q + \eta\Sigma` is

.. math::
    c(\eta) = r_q(\Sigma') + e_q(\Sigma')
    = \tfrac12\sum_j\big[\eta(\lambda_j-1) - \log(1 + \eta(\lambda_j - 1))\big],

the equation :math:`x + \log x = y` that Sec. 3 leaves open. :math:`c(0) = c'(0) = 0`,
:math:`c'(\eta) = \frac\eta2\sum_j\frac{(\lambda_j-1)^2}{1+\eta(\lambda_j-1)} > 0` for
:math:`\eta > 0` (unless every :math:`\lambda_j = 1`, i.e. :math:`\Sigma = \Sigma_q`), so c is
convex and strictly increasing on [0, 1], with :math:`c(1) = r + e`.

What "exact" means for the KL projection. Let :math:`\mathrm{KL} = m + c(1) > \epsilon` (active) and
let :math:`\eta_p` be the closed-form interpolation of the chosen rule (Sec. 3 for
``entropy_kl_projection``, :math:`\epsilon/\mathrm{KL}` for ``kl_projection``), :math:`c_p =
c(\eta_p)`.

* If :math:`m > \epsilon - c_p`, the closed form already moves the mean to
  :math:`m' = \epsilon - c_p` and :math:`\mathrm{KL}' = \epsilon`; the exact variant returns the
  same distribution.
* Otherwise (the case where the paper's projection lands inside) the mean is kept and the
  covariance alone absorbs the remaining budget: :math:`\eta^* \in [\eta_p, 1)` with
  :math:`c(\eta^*) = \epsilon - m`. It exists and is unique because c is continuous and strictly
  increasing, :math:`c(\eta_p) \le \epsilon - m` (the case condition) and
  :math:`c(1) = \mathrm{KL} - m > \epsilon - m`. Then :math:`\mathrm{KL}' = m + c(\eta^*) =
  \epsilon`.

So the result is on the boundary :math:`\mathrm{KL} = \epsilon` for every active input. The
entropy bound still holds: :math:`e_q` is convex in :math:`\eta` with :math:`e_q(0) = 0`, so
:math:`e_q(\Sigma') \le \eta\max(e, 0) \le \beta`. The map is continuous where the two cases meet
(:math:`\eta^* = \eta_p` there) and at the active boundary (:math:`\eta^* \to 1` as
:math:`\mathrm{KL} \downarrow \epsilon`; the closed form of Sec. 3 jumps there when :math:`e < 0`,
since then :math:`\eta_p \to \epsilon/(m + r) < 1`).

The solvers. A fixed number of safeguarded Newton steps (:data:`NEWTON_STEPS`) from a bracket
whose left end is feasible: a step that is not finite or leaves the bracket is replaced by
bisection, and the bracket shrinks with the sign of every evaluation. Each equation is written so
that it is close to linear in the variable at both ends of the bracket:

* soft-max: :math:`\log(\log n - \mathcal H(p)) = \log(\log n - \beta)` in :math:`v = \log\alpha
  \in [v_{lo}, 0]` (:math:`\log n - \mathcal H(p) = \mathrm{KL}(p\|u) \approx \alpha^2\chi^2/2` near
  0; the root near 1 is resolved in :math:`1 - \alpha = -\mathrm{expm1}(v)`), with
  :math:`v_{lo} = \max(\log\alpha_{cf}, \frac12\log\frac{\log n - \beta}{\chi^2(r\|u)})`: feasible
  since :math:`\mathrm{KL}(p\|u) \le \chi^2(p\|u) = \alpha^2\chi^2(r\|u)`;
* Gaussian: :math:`\log\frac{c}{c(1) - c} = \log\frac{t}{c(1) - t}`, :math:`t = \epsilon - m`, in
  :math:`u = \log\frac{\eta}{1-\eta}` (:math:`c \approx c''(0)\eta^2/2` near 0,
  :math:`c(1) - c \approx c'(1)(1-\eta)` near 1), from the larger of :math:`\eta_p` and
  :math:`\sqrt{4t/Q}`, :math:`Q = \sum_j(e^{|\log\lambda_j|} - 1)^2` (feasible since
  :math:`c(\eta) \le \eta^2 Q/4`). For full covariances the :math:`\lambda_j` are the squared
  singular values of M and the root is found in float64 (no autograd).

No data-dependent Python branching: the solvers are plain tensor code with a fixed step count,
usable under ``torch.func.vmap``. On CPU (float32/float64, plain eager mode) the diagonal KL layers
run the fused closed form and refine only the rows where it lands inside, with the same root and
correction fused as well (:func:`exact_diag_inside_std`, ``csrc/kl_diag_exact.cpp``). Measured
accuracy (sweeps over random and extreme inputs, and the property tests): float64 entropy within
1e-14 of :math:`\beta`, KL within ~1e-12 relative of :math:`\epsilon`; float32 within its rounding
(entropy ~4e-6, KL ~2e-4 relative).

Derivatives. Soft-max: a ``torch.autograd.Function`` whose backward applies the implicit function
theorem in closed form, :math:`dv = -(\partial F/\partial v)^{-1}dF` with
:math:`F = \mathcal H(p) - \beta` (derivatives with respect to the logits and to :math:`\beta`).
It uses only its saved inputs and outputs (the log-probabilities and v) with differentiable ops, so
double backward (TRPO's Fisher-vector products) differentiates through it again: first and second
derivatives are both exact (``gradgradcheck`` passes). Gaussian: the root :math:`\eta^*` is
computed detached and followed by one differentiable Newton correction,
:math:`\eta = \eta^* - (c(\eta^*; x) - (\epsilon - m(x)))/c'(\eta^*)` with :math:`c'` detached,
applied to the output to first order (:math:`L(\eta) \approx L(\eta^*) + (\eta - \eta^*)\,
\partial L/\partial\eta`, with :math:`\partial L/\partial\eta` detached). Its value is
:math:`\eta^*` up to rounding and its first derivatives are exactly those of the implicit function;
its second derivatives are not exact (they miss the curvature of :math:`\eta^*(x)`; ProjectionPS,
the user of the KL projection, is first order).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from types import ModuleType
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from ._fast import softmax_exact_fast
from ._ops import interpolate_log_std, shrink_mean
from .entropy import entropy_loss_shift
from .gaussian import kl_parts_log_std, whitened_kl_parts
from .validation import is_plain_eager

Eta2Rule = Callable[[Tensor, Tensor, Tensor, Tensor, Tensor], Tensor]

NEWTON_STEPS: dict[str, dict[torch.dtype, int]] = {
    "softmax": {torch.float64: 5, torch.float32: 3},
    "gaussian": {torch.float64: 5, torch.float32: 4},
}
"""Safeguarded Newton steps per root, by solver and dtype (other dtypes: the float32 count).

Chosen from sweeps over random and extreme inputs: with these counts the float64 results are on
the boundary to ~1e-14 (soft-max entropy) and ~1e-12 relative (Gaussian KL), the float32 results
to their rounding level; one step fewer costs several digits in float64."""


def _steps(kind: str, dtype: torch.dtype) -> int:
    table = NEWTON_STEPS[kind]
    return table.get(dtype, table[torch.float32])


def _log_floor(dtype: torch.dtype) -> float:
    """Smallest log-weight used, log(tiny) + 1: the weight stays a normal number."""
    return math.log(torch.finfo(dtype).tiny) + 1.0


def _bracketed_newton(
    fn: Callable[[Tensor], tuple[Tensor, Tensor]], lo: Tensor, hi: Tensor, steps: int
) -> Tensor:
    """Root of an increasing ``F`` in ``[lo, hi]`` (``F(lo) <= 0 <= F(hi)``), elementwise.

    ``fn(v) -> (F(v), F'(v))``. Starting at ``lo``, each step evaluates F, shrinks the bracket,
    and takes the Newton step, or the bisection step if the Newton step is not finite or leaves
    the bracket. A NaN value of F counts as positive (too far right). Returns the last point.
    """
    v = lo
    for _ in range(steps):
        val, slope = fn(v)
        # selections as m * a + (1 - m) * b with 0/1 float masks (exact, since the operands are
        # finite: the Newton step is sanitised first); torch.where on bool masks is ~30x slower
        # than this arithmetic on CPU
        left = (torch.nan_to_num(val, nan=1.0) <= 0).to(v.dtype)
        right = 1.0 - left
        lo = torch.addcmul(lo * right, left, v)
        hi = torch.addcmul(hi * left, right, v)
        newton = v - val / slope
        ok = ((newton >= lo) & (newton <= hi)).to(v.dtype)
        newton = torch.nan_to_num(newton, nan=0.0, posinf=0.0, neginf=0.0)
        v = torch.addcmul((0.5 * (lo + hi)) * (1.0 - ok), ok, newton)
    return v


_COMPACT_MIN_ROWS = 512
"""Below this many rows, gathering the masked rows costs more than it saves (measured on CPU)."""


def _on_rows(mask: Tensor, fallback: Tensor, fn: Callable[..., Tensor], *rows: Tensor) -> Tensor:
    """``fn(*rows)`` where ``mask``, ``fallback`` elsewhere; each of ``rows`` and the result have
    ``mask``'s shape as leading dimensions.

    In plain eager mode, from :data:`_COMPACT_MIN_ROWS` rows on, ``fn`` sees only the masked rows
    (the root solvers cost a fixed number of passes, and in most batches the bound binds exactly,
    or at all, in a small share of the rows); under ``torch.func`` transforms and
    ``torch.compile``, where data-dependent shapes are not allowed, it runs on every row and the
    result is selected.
    """
    rows = tuple(t.expand(mask.shape + t.shape[mask.dim() :]) for t in rows)
    if mask.numel() < _COMPACT_MIN_ROWS or not is_plain_eager(fallback):
        return torch.where(mask, fn(*rows), fallback)
    index = mask.reshape(-1).nonzero().squeeze(-1)
    if index.numel() == 0:
        return fallback
    flat = fallback.reshape(-1).clone()
    flat[index] = fn(*(t.reshape(-1, *t.shape[mask.dim() :])[index] for t in rows))
    return flat.reshape(fallback.shape)


def _mixture(log_alpha: Tensor, r: Tensor) -> Tensor:
    r""":math:`p = \alpha r + (1-\alpha)/n` from :math:`\log\alpha`, floored at ``tiny``."""
    n = r.shape[-1]
    alpha = log_alpha.exp().unsqueeze(-1)
    rest = -torch.expm1(log_alpha).unsqueeze(-1) / n
    return torch.addcmul(rest, alpha, r).clamp_min(torch.finfo(r.dtype).tiny)


def _softmax_root(
    log_r: Tensor, r: Tensor, beta: Tensor, entropy: Tensor, active: Tensor
) -> Tensor:
    r""":math:`v = \log\alpha` with :math:`\mathcal H(\alpha r + (1-\alpha)u) = \beta` where
    ``active`` (else 0), by Newton on :math:`\log(\log n - \mathcal H) = \log(\log n - \beta)`.

    No autograd. The bracket is :math:`[\max(\log\alpha_{cf},
    \frac12\log\frac{\log n - \beta}{\chi^2(r\|u)}), 0]`.
    """
    n = r.shape[-1]
    log_n = math.log(n)
    tiny = torch.finfo(r.dtype).tiny
    floor = _log_floor(r.dtype) + log_n
    gap = log_n - beta
    log_target = gap.clamp_min(tiny).log()
    divergence = torch.where(active, log_n - entropy, torch.ones_like(entropy))
    chi2 = torch.expm1(log_r + log_n).square().mean(-1).clamp_min(tiny)
    lo = torch.maximum((gap / divergence).clamp_min(tiny).log(), 0.5 * (log_target - chi2.log()))
    lo = lo.clamp(floor, 0.0)
    steps = _steps("softmax", r.dtype)

    def solve(r: Tensor, log_target: Tensor, lo: Tensor) -> Tensor:
        r_c = r - 1.0 / n

        def fn(v: Tensor) -> tuple[Tensor, Tensor]:
            p = _mixture(v, r)
            log_p = p.log()
            g = (log_n + torch.linalg.vecdot(p, log_p)).clamp_min(tiny)  # log n - H(p)
            # d(log n - H)/d log(alpha) = alpha sum_i (r_i - 1/n) log p_i
            return g.log() - log_target, v.exp() * torch.linalg.vecdot(r_c, log_p) / g

        return _bracketed_newton(fn, lo, torch.zeros_like(lo), steps)

    return _on_rows(active, torch.zeros_like(lo), solve, r, log_target, lo)


class _BoundaryMixture(torch.autograd.Function):
    r""":math:`(z, \beta) \mapsto (\log p, v, \log r)` with :math:`r = \operatorname{softmax}(z)`,
    :math:`p = \alpha r + (1-\alpha)/n`, :math:`v = \log\alpha`, :math:`\mathcal H(p) = \beta` where
    :math:`\mathcal H(r) < \beta`, else :math:`p = r`, :math:`v = 0`.

    Backward (implicit function theorem), with :math:`y = \log p` and
    :math:`F = -\sum_i p_i y_i - \beta`:
    :math:`\partial y_i/\partial\log r_j = \delta_{ij}\,\alpha r_i/p_i`,
    :math:`\partial y_i/\partial v = \alpha(r_i - 1/n)/p_i`,
    :math:`\partial F/\partial\log r_j = -(y_j + 1)\alpha r_j`,
    :math:`\partial F/\partial v = -\alpha\sum_i (y_i + 1)(r_i - 1/n)`,
    :math:`\partial F/\partial\beta = -1` and :math:`dv = -(\partial F/\partial v)^{-1}dF`; then
    the ``log_softmax`` backward. It uses only the saved inputs and outputs, with differentiable
    ops, so double backward through it is exact.
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(logits: Tensor, beta: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        log_r = torch.log_softmax(logits, dim=-1)
        r = log_r.exp()
        entropy = -torch.linalg.vecdot(r, log_r)
        active = entropy < beta
        v = _softmax_root(log_r, r, beta, entropy, active)
        out = torch.where(active.unsqueeze(-1), _mixture(v, r).log(), log_r)
        return out, v, log_r

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        logits, beta = inputs
        out, v, log_r = output
        ctx.mark_non_differentiable(log_r)
        ctx.save_for_backward(logits, beta, out, v, log_r)
        ctx.save_for_forward(logits, beta, out, v, log_r)

    @staticmethod
    def jvp(ctx, t_logits: Tensor, t_beta: Tensor | None):
        """Forward mode (``torch.func.jacfwd``, ``hessian``): the same derivatives."""
        _, beta, out, v, log_r = ctx.saved_tensors
        n = log_r.shape[-1]
        tiny = torch.finfo(log_r.dtype).tiny
        r = log_r.exp()
        active = (-torch.linalg.vecdot(r, log_r) < beta).unsqueeze(-1)
        alpha = v.exp().unsqueeze(-1)
        inv_p = torch.exp(-out)
        r_c = r - 1.0 / n
        t_log_r = t_logits - torch.linalg.vecdot(r, t_logits).unsqueeze(-1)
        df_dv = -alpha * torch.linalg.vecdot(out + 1.0, r_c).unsqueeze(-1)
        df_dv = torch.where(active & (df_dv < -tiny), df_dv, -torch.ones_like(df_dv))
        d_f = -torch.linalg.vecdot((out + 1.0) * alpha * r, t_log_r).unsqueeze(-1)
        if t_beta is not None:
            d_f = d_f - t_beta.unsqueeze(-1)
        t_v = torch.where(active, -d_f / df_dv, torch.zeros_like(d_f))
        t_out = torch.where(active, alpha * inv_p * (r * t_log_r + r_c * t_v), t_log_r)
        return t_out, t_v.squeeze(-1), None

    @staticmethod
    def backward(ctx, g_out: Tensor, g_v: Tensor, _g_log_r: Tensor):
        logits, beta, out, v, log_r = ctx.saved_tensors
        if torch.is_grad_enabled():  # double backward: log r as a function of the logits
            log_r = torch.log_softmax(logits, dim=-1)
        n = logits.shape[-1]
        tiny = torch.finfo(logits.dtype).tiny
        r = log_r.exp()
        active = (-torch.linalg.vecdot(r, log_r) < beta).unsqueeze(-1)
        alpha = v.exp().unsqueeze(-1)
        alpha_r = alpha * r
        inv_p = torch.exp(-out)
        r_c = r - 1.0 / n
        df_dv = -alpha * torch.linalg.vecdot(out + 1.0, r_c).unsqueeze(-1)
        df_dv = torch.where(active & (df_dv < -tiny), df_dv, -torch.ones_like(df_dv))
        s = torch.linalg.vecdot(g_out, alpha * r_c * inv_p).unsqueeze(-1) + g_v.unsqueeze(-1)
        coef = torch.where(active, s / df_dv, torch.zeros_like(s))
        g_log_r = torch.where(active, g_out * alpha_r * inv_p, g_out)
        g_log_r = g_log_r + coef * (out + 1.0) * alpha_r
        g_logits = g_log_r - r * g_log_r.sum(-1, keepdim=True)
        return g_logits, coef.squeeze(-1)


def boundary_mix_with_uniform(logits: Tensor, min_entropy: float | Tensor) -> Tensor:
    r"""Exact Sec. 6 projection: entropy exactly ``min_entropy`` where the bound is active.

    Returns :math:`\log(\alpha r + (1-\alpha)/n)`, :math:`r = \operatorname{softmax}(z)`, with
    :math:`\alpha\in(0, 1]` the root of :math:`\mathcal H(\alpha r + (1-\alpha)u) = \beta` where
    :math:`\mathcal H(r) < \beta`, and ``log_softmax(logits)`` elsewhere (see the module
    docstring). Differentiable twice, exactly, and usable under ``torch.func.vmap``.

    Args:
        logits: logits ``[..., n]`` (or normalised log-probabilities: the result is the same).
        min_entropy: :math:`\beta \le \log n`, a float or a tensor broadcasting with
            ``logits[..., 0]``.

    Returns:
        Log-probabilities ``[..., n]``.
    """
    if is_plain_eager(logits):
        fused = softmax_exact_fast(
            logits, min_entropy, _steps("softmax", logits.dtype), _boundary_mixture
        )
        if fused is not None:
            return fused
    return _boundary_mixture(logits, min_entropy)


def _boundary_mixture(logits: Tensor, min_entropy: float | Tensor) -> Tensor:
    """:func:`boundary_mix_with_uniform` as the :class:`_BoundaryMixture` node (eager ops)."""
    n = logits.shape[-1]
    beta = torch.as_tensor(min_entropy, dtype=logits.dtype, device=logits.device)
    batch = torch.broadcast_shapes(logits.shape[:-1], beta.shape)
    out, _, _ = _BoundaryMixture.apply(logits.expand(*batch, n), beta.expand(batch))
    return out


class _Eigen(NamedTuple):
    r"""Per-eigenvalue constants of :math:`c(\eta)`: :math:`\lambda_j`, :math:`\lambda_j - 1`,
    :math:`1/\lambda_j - 1` (overflow-safe) and :math:`c(1)`."""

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
    r""":math:`c(\eta)`, :math:`c(1) - c(\eta)` and :math:`dc/du` (u: the logit of
    :math:`\eta`), each accurate where it is small.

    With :math:`x_j = \eta(\lambda_j - 1)`, :math:`s_j = 1 + x_j = 1 - \eta + \eta\lambda_j`:
    :math:`c = \frac12\sum_j[x_j - \log(1 + x_j)]` (used for :math:`\eta \le 1/2`, where
    :math:`s_j \ge 1/2`), :math:`c(1) - c = \frac12\sum_j[(1-\eta)(\lambda_j - 1) +
    \log(1 + (1-\eta)(1/\lambda_j - 1))]` (used for :math:`\eta > 1/2`; the other one is then the
    difference from :math:`c(1)`, which is at least :math:`c(1)/2` by convexity), and
    :math:`dc/du = \eta(1-\eta)c'(\eta) = \frac{1-\eta}2\sum_j x_j^2/s_j`.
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
    r"""Root :math:`\eta^*\in[\eta_{lo}, 1)` of :math:`c(\eta) = t` where ``inside``. No autograd.

    Newton in :math:`u = \log\frac{\eta}{1-\eta}` on
    :math:`\log\frac{c}{c(1) - c} = \log\frac{t}{c(1) - t}`, which is close to linear in u at
    both ends (:math:`c \approx c''(0)\eta^2/2` near 0; :math:`c(1) - c \approx c'(1)(1-\eta)`).
    The lower end is the larger of :math:`\eta_{lo}` and :math:`\sqrt{4t/Q}`,
    :math:`Q = \sum_j (e^{|\log\lambda_j|} - 1)^2`, since :math:`x - \log(1+x) \le
    x^2/(2\min(1, 1+x)^2)` gives :math:`c(\eta) \le \eta^2 Q/4`.

    Args:
        log_lam: :math:`\log\lambda_j` ``[..., d]``.
        c1: :math:`c(1) = r + e`.
        target: t, with :math:`c(\eta_{lo}) \le t < c(1)` where ``inside``.
        eta_lo: the closed-form :math:`\eta_p`.
        inside: rows to solve; the others get :math:`\eta_{lo}`.

    Returns:
        ``(log_eta, log_gamma)``: :math:`\log\eta^*` and :math:`\log(1-\eta^*)`.
    """
    tiny = torch.finfo(log_lam.dtype).tiny
    big = -_log_floor(log_lam.dtype)
    eta_lo = eta_lo.clamp(tiny, 1.0)
    u_p = eta_lo.log() - (1.0 - eta_lo).clamp_min(tiny).log()
    q = torch.expm1(log_lam.abs()).square().sum(-1)
    log_eta2 = (0.5 * ((4.0 * target).clamp_min(tiny).log() - q.log())).clamp_max(-math.log(2.0))
    u_2 = log_eta2 - torch.log1p(-log_eta2.exp())
    lo = torch.maximum(u_p, u_2).clamp(-big, big)
    steps = _steps("gaussian", log_lam.dtype)

    def solve(log_lam: Tensor, c1: Tensor, target: Tensor, lo: Tensor) -> Tensor:
        eig = _eigen(log_lam, c1)
        log_ratio = target.clamp_min(tiny).log() - (c1 - target).clamp_min(tiny).log()

        def fn(u: Tensor) -> tuple[Tensor, Tensor]:
            log_eta = F.logsigmoid(u)
            c, rest, slope = _cov_terms(log_eta, log_eta - u, eig)
            c, rest = c.clamp_min(tiny), rest.clamp_min(tiny)
            return c.log() - rest.log() - log_ratio, slope * (1.0 / c + 1.0 / rest)

        return _bracketed_newton(fn, lo, torch.full_like(lo, big), steps)

    u = _on_rows(inside, lo, solve, log_lam, c1, target, lo)
    return F.logsigmoid(u), F.logsigmoid(-u)


def _cov_correction(
    log_eta: Tensor, log_gamma: Tensor, log_lam: Tensor, inside: Tensor
) -> tuple[Tensor, Tensor]:
    r"""At :math:`\eta`: :math:`\partial\log s_j/\partial\eta = (\lambda_j - 1)/s_j` and
    :math:`c'(\eta)` (1 where not ``inside``, or not positive). No autograd."""
    eta = log_eta.exp().unsqueeze(-1)
    a = torch.exp(log_eta.unsqueeze(-1) + log_lam)
    s = a + log_gamma.exp().unsqueeze(-1)
    dlog = (a - eta) / (eta * s)
    dc = 0.5 * ((a - eta) * dlog).sum(-1)
    return dlog, torch.where(inside & (dc > 0), dc, torch.ones_like(dc))


def _safe_delta(delta: Tensor, log_eta: Tensor, log_gamma: Tensor, inside: Tensor) -> Tensor:
    r"""The Newton correction where ``inside`` and small, :math:`|\delta| \le 10^{-3}\eta(1-\eta)`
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
    r"""The exact log-std at the detached root :math:`(\log\eta^*, \log(1-\eta^*))`, with one
    differentiable Newton correction (value ~0, exact first derivative; ``dlog, dc`` from
    :func:`_cov_correction`). Differentiable through ``rho`` (the log-std gap) and ``target``."""
    a = torch.exp(log_eta.unsqueeze(-1) + 2.0 * rho)
    log_s = (a + log_gamma.exp().unsqueeze(-1)).log()
    c_star = 0.5 * (a - log_eta.exp().unsqueeze(-1) - log_s).sum(-1)
    delta = _safe_delta(-(c_star - target) / dc, log_eta, log_gamma, inside)
    return q_log_std + 0.5 * (log_s + delta.unsqueeze(-1) * dlog)


def _inside_terms(
    mean: Tensor,
    log_std: Tensor,
    q_mean: Tensor,
    q_log_std: Tensor,
    eps: float | Tensor,
    eta_lo: Tensor,
    kernels: ModuleType,
    correct: bool,
) -> tuple[Tensor, Tensor, list[Tensor]]:
    """``(rho, target, kernels.kl_diag_exact_root(...))`` on inside rows (see
    :func:`exact_diag_inside_std`)."""
    m, r, e = kl_parts_log_std(mean, log_std, q_mean, q_log_std)
    rho = log_std - q_log_std
    target = eps - m
    with torch.no_grad():
        root = kernels.kl_diag_exact_root(
            (2.0 * rho).detach().contiguous(),
            (r + e).detach().contiguous(),
            target.detach().contiguous(),
            eta_lo.contiguous(),
            _steps("gaussian", mean.dtype),
            correct,
        )
    return rho, target, root


def _inside_std_graph(mean, lam, q_mean, q_std, eps, beta, eta_lo, entropy, kernels) -> Tensor:
    """:func:`exact_diag_inside_std` as an autograd graph of tensor ops (second derivatives)."""
    q_log_std = q_std.log()
    log_std = lam + entropy_loss_shift(lam, q_log_std, beta).unsqueeze(-1) if entropy else lam
    rho, target, root = _inside_terms(mean, log_std, q_mean, q_log_std, eps, eta_lo, kernels, False)
    log_eta, log_gamma, dlog, dc = root
    inside = torch.ones_like(dc, dtype=torch.bool)
    return _corrected_log_std(rho, q_log_std, target, log_eta, log_gamma, dlog, dc, inside).exp()


class _InsideStd(torch.autograd.Function):
    r""":func:`exact_diag_inside_std` as one node: the kernel computes the root and the correction's
    terms, and the backward is that of :func:`_corrected_log_std` in closed form. With
    :math:`y_j = g_j\sigma_j`, :math:`\bar\delta = \frac12\sum_j y_j\,\mathrm{dlog}_j`,
    :math:`k = \bar\delta\,\partial\delta/\partial(t - c^*)`:
    :math:`\bar a_j = \frac{y_j + k}{2 s_j} - \frac k2`, :math:`\bar\rho_j = 2a_j\bar a_j`,
    :math:`\bar t = k` (so :math:`\bar\mu = -k(\mu - \mu_q)/\sigma_q^2`), and
    :math:`\bar\lambda = \bar\rho - \frac1d\sum_j\bar\rho_j` where the entropy shift is active
    (else :math:`\bar\rho`). Second derivatives: the graph of :func:`_inside_std_graph`."""

    @staticmethod
    def forward(ctx, mean, lam, q_mean, q_std, eps, beta, eta_lo, entropy, kernels):
        q_log_std = q_std.log()
        if entropy:
            shift = entropy_loss_shift(lam, q_log_std, beta)
            log_std, shift_on = lam + shift.unsqueeze(-1), (shift > 0).to(lam.dtype)
        else:
            log_std, shift_on = lam, None
        _, _, root = _inside_terms(mean, log_std, q_mean, q_log_std, eps, eta_lo, kernels, True)
        _, _, dlog, _, z, a, s, k_delta = root
        std = (q_log_std + z).exp()
        ctx.args = (q_mean, q_std, eps, beta, eta_lo, entropy, kernels)
        ctx.save_for_backward(mean, lam, q_log_std, std, dlog, a, s, k_delta, shift_on)
        return std

    @staticmethod
    def backward(ctx, grad: Tensor):
        mean, lam, q_log_std, std, dlog, a, s, k_delta, shift_on = ctx.saved_tensors
        q_mean = ctx.args[0]
        needs = ctx.needs_input_grad[:2]
        if torch.is_grad_enabled():  # create_graph: differentiate the graph
            wanted = [t for t, need in zip((mean, lam), needs, strict=True) if need]
            with torch.enable_grad():
                out = _inside_std_graph(mean, lam, *ctx.args)
                grads = iter(
                    torch.autograd.grad(out, wanted, grad, create_graph=True, allow_unused=True)
                )
            g_mean, g_lam = (next(grads) if need else None for need in needs)
            return g_mean, g_lam, *([None] * 7)
        y = grad * std
        k = (k_delta * (0.5 * torch.linalg.vecdot(y, dlog))).unsqueeze(-1)
        g_mean = g_lam = None
        if needs[1]:
            rho_bar = 2.0 * a * ((0.5 * (y + k)) / s - 0.5 * k)
            g_lam = rho_bar
            if shift_on is not None:
                d = lam.shape[-1]
                g_lam = rho_bar - (shift_on * (rho_bar.sum(-1) / d)).unsqueeze(-1)
        if needs[0]:
            g_mean = -k * (mean - q_mean) * torch.exp(-2.0 * q_log_std)
        return g_mean, g_lam, *([None] * 7)


def exact_diag_inside_std(
    mean: Tensor,
    lam: Tensor,
    q_mean: Tensor,
    q_std: Tensor,
    eps: float | Tensor,
    beta: float | Tensor,
    eta_lo: Tensor,
    entropy: bool,
    kernels: ModuleType,
) -> Tensor:
    r"""The std of the exact diagonal projections on ``[k, d]`` rows that all land inside with the
    closed form (KL active, mean kept), with the root from the fused CPU kernel.

    ``entropy``: ``entropy_kl_projection`` (Prop. 2's shift of ``lam`` for ``beta`` first, as
    ``kl._entropy_kl_diag``) or ``kl_projection`` (``beta`` unused). The same values and first
    derivatives (w.r.t. ``mean`` and ``lam``) as :func:`dampen_exact_diag` on those rows, up to
    rounding, without its closed form and case analysis: the caller
    (:func:`~projection_layers._fast.kl_diag_projection_fast`) has them from the fused closed-form
    kernel, including ``eta_lo``, the closed-form :math:`\eta_2` ``[k]``.
    ``kernels.kl_diag_exact_root`` (``csrc/kl_diag_exact.cpp``) is :func:`_cov_root` followed by
    :func:`_cov_correction` and the terms of :func:`_corrected_log_std`.
    """
    return _InsideStd.apply(mean, lam, q_mean, q_std, eps, beta, eta_lo, entropy, kernels)


def dampen_exact_diag(
    mean: Tensor,
    log_std: Tensor,
    q_mean: Tensor,
    q_log_std: Tensor,
    eps: Tensor,
    eta2_rule: Eta2Rule,
) -> tuple[Tensor, Tensor]:
    r"""KL step of Sec. 3 for diagonal Gaussians, on the boundary :math:`\mathrm{KL} = \epsilon`.

    The closed form of ``eta2_rule`` where it moves the mean, else the covariance interpolation
    :math:`\eta^*` with :math:`c(\eta^*) = \epsilon - m` (see the module docstring), with
    :math:`\lambda_j = \sigma_j^2/\sigma_{q,j}^2`.

    Args:
        mean: mean after the entropy step ``[..., d]``.
        log_std: log-std after the entropy step ``[..., d]``.
        q_mean: ``[..., d]``.
        q_log_std: ``[..., d]``.
        eps: the KL bound (tensor).
        eta2_rule: the closed-form interpolation ``(m, r, e, eps, active) -> eta2``.

    Returns:
        ``(mean, std)``.
    """
    m, r, e = kl_parts_log_std(mean, log_std, q_mean, q_log_std)
    active = (m + r + e) > eps
    eta2 = eta2_rule(m, r, e, eps, active).clamp(0.0, 1.0)
    closed_log_std = interpolate_log_std(log_std, q_log_std, eta2, active)
    rho = log_std - q_log_std
    _, r2, e2 = kl_parts_log_std(mean, closed_log_std, q_mean, q_log_std)
    cov_kl = r2 + e2
    move = active & (m > eps - cov_kl)
    inside = active & ~move
    target = eps - m
    with torch.no_grad():
        log_lam = 2.0 * rho
        log_eta, log_gamma = _cov_root(log_lam, r + e, target, eta2, inside)
        dlog, dc = _cov_correction(log_eta, log_gamma, log_lam, inside)
    exact_log_std = _corrected_log_std(rho, q_log_std, target, log_eta, log_gamma, dlog, dc, inside)
    new_log_std = torch.where(inside.unsqueeze(-1), exact_log_std, closed_log_std)
    new_mean = shrink_mean(mean, q_mean, m, cov_kl, eps, move)
    return new_mean, new_log_std.exp()


def dampen_exact_full(
    mean: Tensor,
    scale_tril: Tensor,
    log_diag: Tensor,
    q_mean: Tensor,
    q_scale_tril: Tensor,
    eps: Tensor,
    eta2_rule: Eta2Rule,
) -> tuple[Tensor, Tensor]:
    r"""KL step of Sec. 3 for full covariances, on the boundary :math:`\mathrm{KL} = \epsilon`.

    As :func:`dampen_exact_diag`, with :math:`\lambda_j = \sigma_j(M)^2` (singular values of
    :math:`M = A_q^{-1}A`, computed without autograd) for the root, and the differentiable
    Cholesky factor L of :math:`(1-\eta)I + \eta MM^T` from the QR decomposition of
    :math:`[\sqrt{1-\eta}\,I;\ \sqrt{\eta}M^T]` (as the closed form). The correction uses
    :math:`\partial L/\partial\eta = L\,\Phi(L^{-1}(MM^T - I)L^{-T})` (:math:`\Phi`: strictly
    lower triangle plus half the diagonal), from two triangular solves.

    Args:
        mean: ``[..., d]``.
        scale_tril: Cholesky factor after the entropy step ``[..., d, d]``.
        log_diag: the log of its diagonal ``[..., d]``.
        q_mean: ``[..., d]``.
        q_scale_tril: ``[..., d, d]``.
        eps: the KL bound (tensor).
        eta2_rule: the closed-form interpolation ``(m, r, e, eps, active) -> eta2``.

    Returns:
        ``(mean, scale_tril)``.
    """
    d = mean.shape[-1]
    batch, q_tril, rel, m, r, e = whitened_kl_parts(
        mean, scale_tril, log_diag, q_mean, q_scale_tril
    )
    active = (m + r + e) > eps
    eta2 = eta2_rule(m, r, e, eps, active).clamp(0.0, 1.0)
    eta2_s = torch.where(active, eta2, torch.full_like(eta2, 0.5))
    target = eps - m
    with torch.no_grad():
        # the root in float64 (also for float32 inputs): sigma_min(M) has an absolute error of
        # ~eps * sigma_max, which float32 cannot afford for ill-conditioned M
        wide = torch.promote_types(mean.dtype, torch.float64)
        rel64, c1, t64, eta64 = (t.detach().to(wide) for t in (rel, r + e, target, eta2_s))
        log_lam = 2.0 * torch.linalg.svdvals(rel64).clamp_min(torch.finfo(wide).tiny).log()
        eig = _eigen(log_lam, c1)
        c_p, _, _ = _cov_terms(eta64.log(), torch.log1p(-eta64), eig)
        inside = active & (c_p <= t64)
        log_eta, log_gamma = _cov_root(log_lam, c1, t64, eta2.detach().to(wide), inside)
        _, dc = _cov_correction(log_eta, log_gamma, log_lam, inside)
        log_eta, log_gamma, dc = (t.to(mean.dtype) for t in (log_eta, log_gamma, dc))
    sqrt_eta = torch.where(inside, torch.exp(0.5 * log_eta), torch.sqrt(eta2_s))
    sqrt_gamma = torch.where(inside, torch.exp(0.5 * log_gamma), torch.sqrt(1.0 - eta2_s))
    eye = torch.eye(d, dtype=mean.dtype, device=mean.device).expand(*batch, d, d)
    stacked = torch.cat(
        [sqrt_gamma[..., None, None] * eye, sqrt_eta[..., None, None] * rel.transpose(-2, -1)],
        dim=-2,
    )
    upper = torch.linalg.qr(stacked, mode="reduced").R
    sign = torch.where(torch.diagonal(upper, dim1=-2, dim2=-1) < 0, -1.0, 1.0).to(mean.dtype)
    inner = (sign.unsqueeze(-1) * upper).transpose(-2, -1)
    cov_kl = 0.5 * (inner.square().sum((-2, -1)) - d)
    cov_kl = cov_kl - torch.diagonal(inner, dim1=-2, dim2=-1).abs().log().sum(-1)
    with torch.no_grad():
        low = inner.detach()
        x = torch.linalg.solve_triangular(low, rel.detach(), upper=False)
        y = torch.linalg.solve_triangular(low, eye, upper=False)
        sym = x @ x.transpose(-2, -1) - y @ y.transpose(-2, -1)
        phi = torch.tril(sym, -1) + 0.5 * torch.diag_embed(torch.diagonal(sym, dim1=-2, dim2=-1))
        dl_deta = torch.where(inside[..., None, None], low @ phi, torch.zeros_like(low))
    delta = _safe_delta(-(cov_kl - target) / dc, log_eta, log_gamma, inside)
    inner = inner + delta[..., None, None] * dl_deta
    new_tril = torch.where(active[..., None, None], q_tril @ inner, scale_tril.expand(*batch, d, d))
    move = active & ~inside & (m > eps - cov_kl)
    new_mean = shrink_mean(mean.expand(*batch, d), q_mean, m, cov_kl, eps, move)
    return new_mean, new_tril
