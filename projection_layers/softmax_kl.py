r"""The categorical trust region: the I-projection of a soft-max onto a KL ball and an entropy
bound.

The categorical counterpart of the Gaussian projection of Sec. 3 (Eqs. 2-3), with the absolute
entropy bound of Eq. 7. For $r = \operatorname{softmax}(z)$, an old policy $q$, a bound
$\epsilon > 0$ and a bound $\beta$ with $\mathcal H(q) \ge \beta$, the layer returns

$$
p^* = \arg\min_p \mathrm{KL}(p\|r) \quad\text{s.t.}\quad \mathrm{KL}(p\|q) \le \epsilon,
\qquad \mathcal H(p) \ge \beta .
$$

The problem is convex (KL is convex in p, the entropy concave) and $q$ is feasible, so the
Karush-Kuhn-Tucker conditions characterise $p^*$. The Lagrangian
$\mathrm{KL}(p\|r) + \eta(\mathrm{KL}(p\|q) - \epsilon) + \omega(\beta - \mathcal H(p))$,
$\eta, \omega \ge 0$, is stationary on the simplex at

$$
\log p = a\log r + b\log q - \log Z, \qquad a = \frac{1}{1+\eta+\omega},\quad
b = \frac{\eta}{1+\eta+\omega},
$$

with complementary slackness: $\eta > 0$ only where $\mathrm{KL}(p\|q) = \epsilon$, $\omega > 0$
only where $\mathcal H(p) = \beta$. Writing $d = \log r - \log q$ and $c = a + b \in (0, 1]$, the
family is $\log p = a\,d + c\log q - \log Z$. Four cases, tried in this order:

1. **Both bounds hold at r**: $p = r$ (the input's log-probabilities are returned).
2. **Only the entropy bound** ($\eta = 0$, so $c = a$): $p \propto r^a$, the tempered soft-max
   of [`tempered`][projection_layers.tempered], on $\mathcal H = \beta$; valid where its KL to
   q is $\le \epsilon$.
3. **Only the KL bound** ($\omega = 0$, so $c = 1$): the geometric interpolation
   $p_t \propto r^t q^{1-t}$, $t = a \in (0, 1)$, with $\mathrm{KL}(p_t\|q) = \epsilon$; valid
   where its entropy is $\ge \beta$. With $A(t) = \log\mathbb E_q e^{t d}$ (per factor),
   $\mathrm{KL}(p_t\|q) = tA'(t) - A(t)$ and
   $\frac{d}{dt}\mathrm{KL}(p_t\|q) = t A''(t) = t\operatorname{Var}_{p_t}(d) > 0$: the KL
   grows strictly from 0 at $t = 0$ to $\mathrm{KL}(r\|q) > \epsilon$ at $t = 1$, and the root
   is unique.
4. **Both bounds active** (neither single-bound candidate is feasible: by the KKT conditions
   $\eta = 0$ would make $p^*$ the candidate of case 2, $\omega = 0$ that of case 3): the 2-D
   system $\mathrm{KL} = \epsilon$, $\mathcal H = \beta$ in $(a, c)$.

**Case 4 as a monotone 1-D root.** For a fixed $\eta$, the inner problem
$\min_{\mathcal H(p) \ge \beta} \mathrm{KL}(p\|r) + \eta\,\mathrm{KL}(p\|q)$ equals
$(1+\eta)\min_{\mathcal H(p)\ge\beta}\mathrm{KL}(p\|m_t)$ up to a constant, with
$m_t \propto r^t q^{1-t}$, $t = 1/(1+\eta)$: its solution $p(t)$ is the tempered projection of
the geometric mean $m_t$. The dual function $D(\eta)$ is concave with
$D'(\eta) = \mathrm{KL}(p(t)\|q) - \epsilon$ (Danskin; the minimiser is unique), so
$\psi(t) = \mathrm{KL}(p(t)\|q)$ is non-decreasing in t, with $\psi(0) = \mathrm{KL}(q\|q) = 0$
(q satisfies the entropy bound, so tempering leaves it) and $\psi(1) > \epsilon$ in case 4. The
outer root $\psi(t) = \epsilon$ is found by safeguarded Newton steps (`bracketed_newton`) in
$v = \log t$, each evaluation calling the tempered solve on $m_t$; the bracket
$[\log t_{\min}, 0]$ starts feasible at t of the dtype's smallest normal (where $p(t) = q$ to
rounding), the first step at the case-3 root. Convergence is that of a bracketed root of a
monotone function (bisection where Newton leaves the bracket), whatever the start. Its slope comes
from the implicit function theorem through the inner solve (below), without another solve.

**The roots** use $F(v) = \log\mathrm{KL} - \log\epsilon$ in $v = \log t$, close to linear at
both ends ($\mathrm{KL}(p_t\|q) \approx t^2\operatorname{Var}_q(d)/2$ near 0). Case 3's bracket
starts feasible at $t_{\min} = \max(\epsilon/\Delta_1, \sqrt{8\epsilon/\Delta_2})$,
$\Delta_1 = \sum_g\Delta_g$, $\Delta_2 = \sum_g\Delta_g^2$, $\Delta_g$ the range of $d$ in
factor g, since $\mathrm{KL}(p_t\|q) = tA'(t) - A(t) \le \min(t\Delta, t^2\Delta^2/8)$.
With ``exact=True`` the result is the last Newton iterate where it has converged to the
rounding of F (on the active bounds), else the bracket's feasible end; with ``exact=False``
fewer steps and the bracket's feasible end (inside the KL ball, close to its boundary).

**Derivatives** (implicit function theorem). With $T = (d, \log q)$, $\theta = (a, c)$ and
$\Sigma = \operatorname{Cov}_p(T)$ (summed over factors), $\nabla_\theta\mathcal H = -\Sigma\theta$
and $\nabla_\theta\mathrm{KL} = \Sigma(\theta - e_2)$; with respect to the inputs, for $i$ in
factor g and $\ell = \log p - \log q$,
$\partial\mathcal H/\partial d_i = -a\,p_i(\log p_i + \mathcal H_g)$,
$\partial\mathcal H/\partial\log q_i|_d = -c\,p_i(\log p_i + \mathcal H_g)$,
$\partial\mathrm{KL}/\partial d_i = a\,p_i(\ell_i - \mathrm{KL}_g)$ and
$\partial\mathrm{KL}/\partial\log q_i|_d = c\,p_i(\ell_i - \mathrm{KL}_g) - p_i$. The active
constraints $G(\theta(u), d, \log q) = (\beta, \epsilon)$ with $u$ the free multipliers
($\theta_u = (1, 0)$ in case 3, $(1, 1)$ in case 2, the identity in case 4) give
$\bar u = \theta_u^\top\bar\theta$, $w = (G_\theta\theta_u)^{-\top}\bar u$, the bounds'
cotangents $w$ and the inputs' $-G_{d,\log q}^\top w$; the 2x2 system of case 4 has determinant
$a\det\Sigma$. The backward uses differentiable ops on the saved inputs and outputs only, so
second derivatives (TRPO's Fisher-vector products) are exact too.

**Products of categoricals** (``sizes``, ``MultiDiscrete``; ``MultiBinary`` as factors of size
2): KL and entropy are the totals over the factors, and the same Lagrangian gives one shared
$(a, b)$ for all factors.

**Masked logits** (``-inf``) are not supported: the layer raises ``ValueError`` on non-finite
logits or ``q_log_probs`` (the tempered solve it reuses needs finite logits).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from ._numerics import bracketed_newton, log_floor, on_rows
from ._validation import (
    _can_inspect,
    as_bound,
    check_min_entropy,
    check_positive,
    is_plain_eager,
    rounding_slack,
)
from .tempered import _check_sizes, _groups, _ranges, tempered_temperature

SOFTMAX_KL_NEWTON_STEPS: dict[bool, dict[torch.dtype, int]] = {
    True: {torch.float64: 12, torch.float32: 10},
    False: {torch.float64: 6, torch.float32: 5},
}
"""Newton steps of each KL root at most, by ``exact`` and dtype (other dtypes: the float32 count).
In eager mode a solve stops as soon as every row has converged; ``exact=False`` stops at a
relative KL error of `INEXACT_RTOL` and keeps the bracket's feasible end."""

INEXACT_RTOL = 1e-3
r"""``exact=False``: the KL roots stop once $|\log(\mathrm{KL}/\epsilon)| \le$ 1e-3."""

_ACCEPT_ULPS = 8.0
r"""A root is converged where $|\mathrm{KL} - \epsilon|$ is within 8 ulp of the size of the KL's
terms, $\epsilon + 2\mathcal H(q) + 1$ (the KL is a difference of expectations of that size)."""


class _Family(NamedTuple):
    """Quantities of $\\log p = a d + c \\log q - \\log Z$ per factor, totals over factors."""

    logs: list[Tensor]  # log p per part
    entropy: Tensor  # [...]
    kl: Tensor  # [...], KL(p || q)
    part_entropy: list[Tensor]  # per part, reduced over categories only
    part_kl: list[Tensor]
    var_d: Tensor
    cov_dy: Tensor
    var_y: Tensor
    var_x: Tensor  # Var(d + log q) = Var(log r), computed directly (no cancellation)


def _total(t: Tensor, batch_dim: int) -> Tensor:
    extra = t.dim() - batch_dim
    return t.sum(tuple(range(-extra, 0))) if extra else t


def _expand(s: Tensor, like: Tensor) -> Tensor:
    return s.reshape(s.shape + (1,) * (like.dim() - s.dim()))


def _family(a: Tensor, c: Tensor, d_parts: list[Tensor], y_parts: list[Tensor]) -> _Family:
    """The distribution with multipliers ``(a, c)`` ``[...]`` and its moments."""
    batch = a.dim()
    logs, part_h, part_kl = [], [], []
    tot = {k: None for k in ("h", "kl", "dd", "dy", "yy", "xx")}

    def add(key: str, value: Tensor) -> None:
        value = _total(value, batch)
        tot[key] = value if tot[key] is None else tot[key] + value

    for d, y in zip(d_parts, y_parts, strict=True):
        log_p = torch.log_softmax(_expand(a, d) * d + _expand(c, y) * y, dim=-1)
        p = log_p.exp()
        h = -torch.linalg.vecdot(p, log_p)
        kl = torch.linalg.vecdot(p, log_p - y)
        dc = d - torch.linalg.vecdot(p, d).unsqueeze(-1)
        yc = y - torch.linalg.vecdot(p, y).unsqueeze(-1)
        xc = dc + yc
        logs.append(log_p)
        part_h.append(h)
        part_kl.append(kl)
        add("h", h)
        add("kl", kl)
        add("dd", torch.linalg.vecdot(p, dc.square()))
        add("dy", torch.linalg.vecdot(p, dc * yc))
        add("yy", torch.linalg.vecdot(p, yc.square()))
        add("xx", torch.linalg.vecdot(p, xc.square()))
    return _Family(
        logs, tot["h"], tot["kl"], part_h, part_kl, tot["dd"], tot["dy"], tot["yy"], tot["xx"]
    )


def _target(kl_scale: Tensor, eps: Tensor, exact: bool) -> tuple[Tensor, Tensor]:
    """The root's target $\\log$ KL and its tolerance: $\\log\\epsilon$ to the rounding of
    the KL (``exact``), else $\\log\\epsilon - \\delta/2$ to $\\delta/2$,
    $\\delta$ = `INEXACT_RTOL`, so that an accepted root has KL in
    $[\\epsilon e^{-\\delta}, \\epsilon]$."""
    rounding = _ACCEPT_ULPS * torch.finfo(eps.dtype).eps * kl_scale / eps
    if exact:
        return eps.log(), rounding
    return eps.log() - 0.5 * INEXACT_RTOL, rounding.clamp_min(0.5 * INEXACT_RTOL)


def _finish(fn, v: Tensor, lo: Tensor, converged: Tensor, tol: Tensor) -> Tensor:
    """The last iterate where it converged to ``tol``, else the bracket's feasible end."""
    if is_plain_eager(v) and bool(converged.all()):
        return v
    val, _ = fn(v)
    return torch.where(converged | (val.abs() <= tol), v, lo)


def _kl_root(
    d: Tensor, y: Tensor, eps: Tensor, kl_scale: Tensor, sizes: tuple[int, ...], exact: bool
) -> Tensor:
    """Case 3: $v = \\log t$ with $\\mathrm{KL}(p_t\\|q) = \\epsilon$, $p_t \\propto r^t
    q^{1-t}$, never on the infeasible side beyond the tolerance. No autograd."""
    dtype = d.dtype
    tiny = torch.finfo(dtype).tiny
    d_parts, y_parts = _groups(d, sizes), _groups(y, sizes)
    log_eps, tol = _target(kl_scale, eps, exact)
    one = torch.ones_like(eps)

    def fn(v: Tensor) -> tuple[Tensor, Tensor]:
        t = v.exp()
        fam = _family(t, one, d_parts, y_parts)
        kl = fam.kl.clamp_min(tiny)
        # d KL / d log t = t^2 Var_p(d)
        return kl.log() - log_eps, t.square() * fam.var_d / kl

    lin, quad = _ranges(d_parts, d.shape[:-1])
    t_lo = torch.maximum(eps / lin.clamp_min(tiny), (8.0 * eps / quad.clamp_min(tiny)).sqrt())
    lo = t_lo.clamp(tiny, 1.0).log().clamp_min(log_floor(dtype))
    # the second-order guess KL ~ t^2 Var_q(d) / 2 starts the steps where it is feasible
    var_q = _family(torch.zeros_like(eps), one, d_parts, y_parts).var_d
    guess = (0.5 * (math.log(2.0) + log_eps - var_q.clamp_min(tiny).log())).clamp(max=0.0)
    lo = torch.where((fn(guess)[0] <= 0) & (guess > lo), guess, lo)
    steps = SOFTMAX_KL_NEWTON_STEPS[exact].get(dtype, SOFTMAX_KL_NEWTON_STEPS[exact][torch.float32])
    v, lo, converged = bracketed_newton(
        fn, lo, torch.zeros_like(lo), steps, feasible_end=True, tol=tol
    )
    return _finish(fn, v, lo, converged, tol)


def _geometric(t: Tensor, d: Tensor, y: Tensor) -> Tensor:
    """Logits $\\log q + t d$ of $m_t \\propto r^t q^{1-t}$."""
    return y + t.unsqueeze(-1) * d


def _both_root(
    d: Tensor,
    y: Tensor,
    eps: Tensor,
    beta: Tensor,
    kl_scale: Tensor,
    start: Tensor,
    sizes: tuple[int, ...],
    exact: bool,
) -> Tensor:
    """Case 4: $v = \\log t$ with $\\mathrm{KL}(p(t)\\|q) = \\epsilon$, $p(t)$ the tempered
    projection of $m_t$ onto $\\mathcal H \\ge \\beta$. No autograd."""
    dtype = d.dtype
    tiny = torch.finfo(dtype).tiny
    d_parts, y_parts = _groups(d, sizes), _groups(y, sizes)
    log_eps, tol = _target(kl_scale, eps, exact)

    def fn(v: Tensor) -> tuple[Tensor, Tensor]:
        t = v.exp()
        s = tempered_temperature(_geometric(t, d, y), beta, sizes)
        a = s * t
        fam = _family(a, s, d_parts, y_parts)
        kl = fam.kl.clamp_min(tiny)
        # theta(t) = s(t) (t, 1) in (a, c); where the tempering is active, H(theta) = beta
        # gives s' = -s gH.(1, 0) / gH.(t, 1), with gH = -Sigma theta
        sig_t1 = fam.var_d * t + fam.cov_dy  # (Sigma (t, 1))_1
        sig_t2 = fam.cov_dy * t + fam.var_y  # (Sigma (t, 1))_2
        var_g = t * sig_t1 + sig_t2  # Var_p(t d + log q) >= 0
        tempered = s < 1
        var_g_safe = torch.where(tempered & (var_g > tiny), var_g, torch.ones_like(var_g))
        ds = torch.where(tempered, -s * sig_t1 / var_g_safe, torch.zeros_like(s))
        # theta' = (s' t + s, s'); dKL = gK . theta', gK = Sigma (theta - e_2)
        gk1 = fam.var_d * a + fam.cov_dy * (s - 1.0)
        gk2 = fam.cov_dy * a + fam.var_y * (s - 1.0)
        slope = gk1 * (ds * t + s) + gk2 * ds
        return kl.log() - log_eps, t * slope / kl

    lo = torch.full_like(eps, log_floor(dtype))
    steps = SOFTMAX_KL_NEWTON_STEPS[exact].get(dtype, SOFTMAX_KL_NEWTON_STEPS[exact][torch.float32])
    v, lo, converged = bracketed_newton(
        fn, lo, torch.zeros_like(lo), steps, feasible_end=True, tol=tol, start=start
    )
    return _finish(fn, v, lo, converged, tol)


class _Multipliers(torch.autograd.Function):
    r"""$(\log r, \log q, \epsilon, \beta) \mapsto (a, c, \text{case})$: the multipliers of the
    projection $\log p = a(\log r - \log q) + c\log q - \log Z$ per row, and which bounds are
    active (bit 1: KL, bit 2: entropy; not differentiable).

    Backward by the implicit function theorem (see the module docstring), from differentiable
    ops on the saved inputs and outputs (double backward is exact).
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(
        x: Tensor, y: Tensor, eps: Tensor, beta: Tensor, sizes: tuple[int, ...], exact: bool
    ) -> tuple[Tensor, Tensor, Tensor]:
        d = x - y
        d_parts, y_parts = _groups(d, sizes), _groups(y, sizes)
        ones = torch.ones_like(eps)
        at_r = _family(ones, ones, d_parts, y_parts)
        at_q = _family(torch.zeros_like(eps), ones, d_parts, y_parts)
        kl_scale = eps + 2.0 * at_q.entropy.abs() + 1.0
        need_kl = at_r.kl > eps
        need_h = at_r.entropy < beta
        # case 2: the tempered projection of r, valid where its KL to q is within the ball
        s = tempered_temperature(x, beta, sizes)
        kl_h = _family(s, s, d_parts, y_parts).kl
        ok_h = need_h & (kl_h <= eps)
        # case 3: the geometric interpolation, valid where its entropy is above the bound
        live_kl = need_kl & ~ok_h
        v_kl = on_rows(
            live_kl,
            torch.zeros_like(eps),
            lambda d, y, e, k: _kl_root(d, y, e, k, sizes, exact),
            d,
            y,
            eps,
            kl_scale,
        )
        t_kl = v_kl.exp()
        h_kl = _family(t_kl, ones, d_parts, y_parts).entropy
        ok_kl = live_kl & (h_kl >= beta)
        both = (need_kl | need_h) & ~ok_h & ~ok_kl
        # case 4, from the case-3 root where it exists (else t = 1)
        v_both = on_rows(
            both,
            torch.zeros_like(eps),
            lambda d, y, e, b, k, v0: _both_root(d, y, e, b, k, v0, sizes, exact),
            d,
            y,
            eps,
            beta,
            kl_scale,
            v_kl,
        )
        t_both = v_both.exp()
        s_both = torch.where(
            both, tempered_temperature(_geometric(t_both, d, y), beta, sizes), ones
        )
        a = torch.where(ok_h, s, torch.where(ok_kl, t_kl, torch.where(both, s_both * t_both, ones)))
        c = torch.where(ok_h, s, torch.where(both, s_both, ones))
        kl_bit = (ok_kl | both).to(x.dtype)
        h_bit = (ok_h | both).to(x.dtype)
        return a, c, kl_bit + 2.0 * h_bit

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        x, y, eps, beta, sizes, _ = inputs
        a, c, case = output
        ctx.sizes = sizes
        ctx.mark_non_differentiable(case)
        ctx.save_for_backward(x, y, a, c, case)

    @staticmethod
    def backward(ctx, g_a: Tensor, g_c: Tensor, _g_case: Tensor):
        x, y, a, c, case = ctx.saved_tensors
        sizes = ctx.sizes
        tiny = torch.finfo(x.dtype).tiny
        d = x - y
        d_parts, y_parts = _groups(d, sizes), _groups(y, sizes)
        fam = _family(a, c, d_parts, y_parts)
        kl_on = (case == 1.0) | (case == 3.0)
        h_on = case >= 2.0
        only_kl = kl_on & ~h_on
        only_h = h_on & ~kl_on
        both = kl_on & h_on
        # gradients of H and KL in theta = (a, c): gH = -Sigma theta, gK = Sigma (theta - e_2)
        h1 = -(fam.var_d * a + fam.cov_dy * c)
        h2 = -(fam.cov_dy * a + fam.var_y * c)
        k1 = fam.var_d * a + fam.cov_dy * (c - 1.0)
        k2 = fam.cov_dy * a + fam.var_y * (c - 1.0)
        det = h1 * k2 - h2 * k1

        def safe(ok: Tensor, den: Tensor) -> Tensor:
            return torch.where(ok & (den.abs() > tiny**0.5), den, torch.ones_like(den))

        # case 3: u = a, theta_u = (1, 0), M = gK_1 (= a Var(d)); case 2: u = a = c,
        # theta_u = (1, 1), M = -a Var(log r); case 4: the 2x2 system M^T w = g_theta
        m_kl, m_h, m_2 = safe(only_kl, k1), safe(only_h, -a * fam.var_x), safe(both, det)
        zero = torch.zeros_like(g_a)
        w_k = torch.where(only_kl, g_a / m_kl, zero)
        w_h = torch.where(only_h, (g_a + g_c) / m_h, zero)
        w_h = torch.where(both, (k2 * g_a - k1 * g_c) / m_2, w_h)
        w_k = torch.where(both, (h1 * g_c - h2 * g_a) / m_2, w_k)
        w_k = torch.where(only_kl | (both & (det.abs() > tiny**0.5)), w_k, zero)
        w_h = torch.where(only_h | (both & (det.abs() > tiny**0.5)), w_h, zero)
        # inputs: -(w_H dH + w_K dKL) in (d, log q), then x = d + log q
        g_d, g_y = [], []
        for log_p, y_g, h_g, kl_g in zip(
            fam.logs, y_parts, fam.part_entropy, fam.part_kl, strict=True
        ):
            p = log_p.exp()
            dh = p * (log_p + h_g.unsqueeze(-1))  # -dH/d(a d) per unit multiplier
            dk = p * (log_p - y_g - kl_g.unsqueeze(-1))
            wh, wk = _expand(w_h, p), _expand(w_k, p)
            g_d.append(_expand(a, p) * (wh * dh - wk * dk))
            g_y.append(_expand(c, p) * (wh * dh - wk * dk) + wk * p)
        g_d, g_y = _join(g_d, sizes), _join(g_y, sizes)
        return g_d, g_y - g_d, w_k, w_h, None, None


def _join(parts: list[Tensor], sizes: tuple[int, ...]) -> Tensor:
    """The inverse of `_groups`: ``[..., N]`` from the parts."""
    if len(sizes) == 1:
        return parts[0]
    if len(set(sizes)) == 1:
        return parts[0].flatten(-2)
    return torch.cat(parts, dim=-1)


def _log_softmax_parts(t: Tensor, sizes: tuple[int, ...]) -> Tensor:
    return _join([torch.log_softmax(p, dim=-1) for p in _groups(t, sizes)], sizes)


def _check_inputs(logits: Tensor, q_log_probs: Tensor) -> None:
    for name, t in (("logits", logits), ("q_log_probs", q_log_probs)):
        if t.dim() < 1 or t.shape[-1] < 1:
            raise ValueError(f"{name} must have shape [..., n] with n >= 1, got {tuple(t.shape)}")
    if logits.shape[-1] != q_log_probs.shape[-1]:
        raise ValueError(
            f"logits [..., {logits.shape[-1]}] and q_log_probs [..., {q_log_probs.shape[-1]}] "
            "must have the same last dimension"
        )
    for name, t in (("logits", logits), ("q_log_probs", q_log_probs)):
        if _can_inspect(t) and t.numel() and not bool(torch.isfinite(t.detach()).all()):
            raise ValueError(
                f"{name} must be finite (allowed range (-inf, inf)); masked (-inf) entries are "
                "not supported by the KL projection"
            )


def _check_q_entropy(y: Tensor, beta: Tensor, sizes: tuple[int, ...]) -> None:
    r"""Raise unless $\mathcal H(q) \ge \beta$ (to rounding) in every row: q must be feasible."""
    if not (_can_inspect(y) and _can_inspect(beta)) or y.numel() == 0:
        return
    ones = torch.ones(y.shape[:-1], dtype=y.dtype, device=y.device)
    zeros = torch.zeros_like(ones)
    h = _family(zeros, ones, _groups(torch.zeros_like(y), sizes), _groups(y, sizes)).entropy
    low = h < beta - rounding_slack(h, beta, None)
    if bool(low.any()):
        raise ValueError(
            "min_entropy must be <= the entropy of q (q_log_probs), which must satisfy the "
            f"entropy bound; got min_entropy up to {float(beta.max())} and H(q) down to "
            f"{float(h[low].min())}"
        )


def softmax_entropy_kl_projection(
    logits: Tensor,
    q_log_probs: Tensor,
    eps: float | Tensor,
    min_entropy: float | Tensor | None = None,
    sizes: Sequence[int] | None = None,
    exact: bool = False,
) -> Tensor:
    r"""Log-probabilities of the I-projection of ``softmax(logits)`` onto
    $\mathrm{KL}(p\|q) \le \epsilon$ and $\mathcal H(p) \ge \beta$ (see
    [`softmax_kl`][projection_layers.softmax_kl]): ``log_softmax(logits)`` where both bounds
    hold, else $\log p = a\log r + b\log q - \log Z$ with the KKT multipliers.

    Args:
        logits: ``[..., N]`` (or log-probabilities: the result is the same); with ``sizes``, the
            factors' logits side by side.
        q_log_probs: the old policy's log-probabilities ``[..., N]`` (normalised per factor
            here), broadcasting with ``logits``; it must satisfy the entropy bound.
        eps: $\epsilon > 0$, float or tensor broadcasting with the batch shape ``[...]``.
        min_entropy: $\beta \le \sum_g\log n_g$ and $\le \mathcal H(q)$, float or tensor
            broadcasting with ``[...]``; ``None``: no entropy bound.
        sizes: the factors' category counts (``MultiDiscrete``; ``MultiBinary`` as factors of
            2); KL and entropy are the totals over factors. Default: one factor.
        exact: land on the boundary of the active bounds (to rounding); else the KL bound may
            hold with a relative slack of up to `INEXACT_RTOL` (fewer Newton steps).

    Returns:
        Log-probabilities ``[..., N]``, normalised per factor.

    Raises:
        ValueError: for ``eps <= 0``, ``min_entropy`` above $\sum_g\log n_g$ or above
            $\mathcal H(q)$, mismatched shapes or ``sizes``, or non-finite inputs.
    """
    _check_inputs(logits, q_log_probs)
    sizes = _check_sizes(sizes, logits.shape[-1])
    check_positive("eps", eps)
    n = logits.shape[-1]
    batch = torch.broadcast_shapes(logits.shape[:-1], q_log_probs.shape[:-1])
    e = as_bound(eps, logits)
    if min_entropy is None:
        b = torch.full((), -math.inf, dtype=logits.dtype, device=logits.device)
    else:
        check_min_entropy(min_entropy, math.prod(sizes))
        b = as_bound(min_entropy, logits)
    batch = torch.broadcast_shapes(batch, e.shape, b.shape)
    x = _log_softmax_parts(logits, sizes).expand(*batch, n)
    y = _log_softmax_parts(q_log_probs, sizes).expand(*batch, n)
    e, b = e.expand(batch), b.expand(batch)
    if min_entropy is not None:
        _check_q_entropy(y, b, sizes)
    if x.numel() == 0:
        return x + 0.0 * y
    a, c, case = _Multipliers.apply(x, y, e, b, sizes, bool(exact))
    out = _log_softmax_parts(a.unsqueeze(-1) * (x - y) + c.unsqueeze(-1) * y, sizes)
    return torch.where((case == 0).unsqueeze(-1), x, out)


def softmax_entropy_kl_feasible(
    log_probs: Tensor,
    q_log_probs: Tensor,
    eps: float | Tensor,
    min_entropy: float | Tensor | None = None,
    sizes: Sequence[int] | None = None,
    atol: float | None = None,
) -> Tensor:
    r"""Whether $\mathrm{KL}(p\|q) \le \epsilon$ and $\mathcal H(p) \ge \beta$ hold up to
    rounding (`rounding_slack()`, or ``atol``) per row of ``log_probs [..., N]``; a bool tensor
    ``[...]``. Totals over factors with ``sizes``; the inputs are normalised per factor."""
    sizes = _check_sizes(sizes, log_probs.shape[-1])
    x = _log_softmax_parts(log_probs, sizes)
    y = _log_softmax_parts(q_log_probs, sizes)
    x, y = torch.broadcast_tensors(x, y)
    ones = torch.ones(x.shape[:-1], dtype=x.dtype, device=x.device)
    fam = _family(ones, ones, _groups(x - y, sizes), _groups(y, sizes))
    e = as_bound(eps, fam.kl)
    ok = fam.kl <= e + rounding_slack(fam.kl, e, atol)
    if min_entropy is not None:
        b = as_bound(min_entropy, fam.entropy)
        ok = ok & (fam.entropy >= b - rounding_slack(fam.entropy, b, atol))
    return ok


class SoftmaxEntropyKLProjection(nn.Module):
    r"""The categorical trust region: $\mathrm{KL}(\pi(\cdot|s)\|q(\cdot|s)) \le \epsilon$ and
    $\mathcal H(\pi(\cdot|s)) \ge \beta$ in every state (Eqs. 2 and 7), by the I-projection of
    the soft-max (see [`softmax_kl`][projection_layers.softmax_kl]).

    ``forward(logits [..., N], q_log_probs [..., N]) -> log_probs [..., N]``, equal to
    ``log_softmax(logits)`` where both bounds hold. See
    [`softmax_entropy_kl_projection()`][projection_layers.functional.softmax_entropy_kl_projection].

    Args:
        eps: the KL bound $\epsilon > 0$.
        min_entropy: the entropy bound $\beta$ (at most $\mathcal H(q)$ for every q passed);
            ``None``: the KL bound alone.
        sizes: category counts of independent factors side by side (``MultiDiscrete``;
            ``MultiBinary`` as factors of 2); the bounds are on the totals.
        exact: land on the boundary of the active bounds; else possibly inside the KL ball.

    Example:
        >>> proj = SoftmaxEntropyKLProjection(eps=0.05, min_entropy=0.5)
        >>> log_p = proj(logits, old_log_probs)
        >>> dist = torch.distributions.Categorical(logits=log_p)
    """

    def __init__(
        self,
        eps: float,
        min_entropy: float | None = None,
        sizes: Sequence[int] | None = None,
        exact: bool = False,
    ) -> None:
        super().__init__()
        check_positive("eps", eps)
        if min_entropy is not None and not math.isfinite(min_entropy):
            raise ValueError(f"min_entropy must be finite or None, got {min_entropy}")
        self.eps = float(eps)
        self.min_entropy = None if min_entropy is None else float(min_entropy)
        self.sizes = None if sizes is None else tuple(int(k) for k in sizes)
        self.exact = bool(exact)

    def forward(
        self,
        logits: Tensor,
        q_log_probs: Tensor,
        eps: float | Tensor | None = None,
        min_entropy: float | Tensor | None = None,
    ) -> Tensor:
        """Project ``logits`` against ``q_log_probs``; ``eps`` and ``min_entropy`` override the
        stored bounds for this call."""
        return softmax_entropy_kl_projection(
            logits,
            q_log_probs,
            self.eps if eps is None else eps,
            self.min_entropy if min_entropy is None else min_entropy,
            self.sizes,
            self.exact,
        )

    def feasible(
        self,
        log_probs: Tensor,
        q_log_probs: Tensor,
        eps: float | Tensor | None = None,
        min_entropy: float | Tensor | None = None,
        atol: float | None = None,
    ) -> Tensor:
        """Whether each row of ``log_probs`` satisfies both bounds against ``q_log_probs`` up
        to rounding (a bool tensor ``[...]``)."""
        return softmax_entropy_kl_feasible(
            log_probs,
            q_log_probs,
            self.eps if eps is None else eps,
            self.min_entropy if min_entropy is None else min_entropy,
            self.sizes,
            atol,
        )

    def extra_repr(self) -> str:
        extra = f", min_entropy={self.min_entropy}" if self.min_entropy is not None else ""
        extra += f", sizes={list(self.sizes)}" if self.sizes is not None else ""
        extra += ", exact=True" if self.exact else ""
        return f"eps={self.eps}{extra}"


__all__ = [
    "SoftmaxEntropyKLProjection",
    "softmax_entropy_kl_feasible",
    "softmax_entropy_kl_projection",
]
