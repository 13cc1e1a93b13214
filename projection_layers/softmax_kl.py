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
Where the guess $t^2\operatorname{Var}_q(d)/2 = \epsilon$ is infeasible (a peaked q, where the KL
grows like $e^{-\Delta(1-t)}$), the first step is Newton's from $t = 1$. A KL within its own
rounding of the target counts as a root (F = 0, on either side; `_ACCEPT_ULPS`); where the KL is
below its rounding its slope is noise and the step bisects. ``exact=True`` keeps the last iterate
where it is a root, else the bracket's feasible end; ``exact=False`` accepts any KL in
$[\epsilon e^{-\delta}, \epsilon]$, $\delta$ = `INEXACT_RTOL`, in fewer steps. **The solve
runs in float64** for any input dtype: a float32 KL of $10^{-2}$ is noise where q has
log-probabilities of $-10^3$, and the bounds must hold on a float32 result as well.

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
logits or ``q_log_probs``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from ._numerics import PositionalFunction, bracketed_newton, log_floor, on_rows
from ._support import check_sizes as _check_sizes
from ._support import groups as _groups
from .tempered import tempered_temperature
from .validation import (
    _can_inspect,
    as_bound,
    check_min_entropy,
    check_positive,
    is_plain_eager,
    rounding_slack,
)

SOFTMAX_KL_NEWTON_STEPS = 24
"""Newton steps of each KL root at most (the solves run in float64). In eager mode a solve stops
as soon as every row has converged: 4-11 steps for most inputs, up to 23 for a q with
log-probabilities of -1e3 against saturated logits (a sweep over n = 2..100, logits of scale 0 to
1e4, q from uniform to that, eps from 1e-4 to 1 and both bounds); a row that has not converged
keeps the feasible end of its bracket."""

INEXACT_RTOL = 1e-3
r"""``exact=False``: a KL root is accepted anywhere in $[\epsilon e^{-\delta}, \epsilon]$,
$\delta$ = 1e-3 (fewer steps than on the boundary)."""

_ACCEPT_ULPS = 32.0
r"""The rounding of a computed KL: 32 ulp of the size of its terms,
$2\mathcal H(p) + \mathrm{KL} + \mathbb E_p|a d + c\log q| + 1$ (the KL is a difference of
expectations of $|\log p|$ and $|\log q|$, and $\log p$ comes from logits of that size). Within
it of the target a root counts as converged, on either side."""


class _Family(NamedTuple):
    """Quantities of $\\log p = a d + c \\log q - \\log Z$ per factor, totals over factors."""

    logs: list[Tensor]  # log p per part
    entropy: Tensor  # [...]
    kl: Tensor  # [...], KL(p || q)
    part_entropy: list[Tensor]  # per part, reduced over categories only
    part_kl: list[Tensor]
    var_d: Tensor | None
    cov_dy: Tensor | None
    var_y: Tensor | None
    var_x: Tensor | None  # Var(d + log q) = Var(log r), computed directly (no cancellation)
    size: Tensor  # E_p |a d + c log q|, the size of the logits (for the KL's rounding)


def _total(t: Tensor, batch_dim: int) -> Tensor:
    extra = t.dim() - batch_dim
    return t.sum(tuple(range(-extra, 0))) if extra else t


def _expand(s: Tensor, like: Tensor) -> Tensor:
    return s.reshape(s.shape + (1,) * (like.dim() - s.dim()))


def _family(
    a: Tensor, c: Tensor, d_parts: list[Tensor], y_parts: list[Tensor], moments: int = 3
) -> _Family:
    """The distribution with multipliers ``(a, c)`` ``[...]`` and its moments: with
    ``moments`` 0 none (None), 1 ``var_d``, 2 also ``cov_dy`` and ``var_y``, 3 also ``var_x``
    (a root's step needs only some of them: fewer ops)."""
    batch = a.dim()
    logs, part_h, part_kl = [], [], []
    tot = {k: None for k in ("h", "kl", "dd", "dy", "yy", "xx", "size")}

    def add(key: str, value: Tensor) -> None:
        value = _total(value, batch)
        tot[key] = value if tot[key] is None else tot[key] + value

    for d, y in zip(d_parts, y_parts, strict=True):
        logits = _expand(a, d) * d + _expand(c, y) * y
        log_p = torch.log_softmax(logits, dim=-1)
        p = log_p.exp()
        h = -torch.linalg.vecdot(p, log_p)
        kl = torch.linalg.vecdot(p, log_p - y)
        logs.append(log_p)
        part_h.append(h)
        part_kl.append(kl)
        add("h", h)
        add("kl", kl)
        add("size", torch.linalg.vecdot(p, logits.abs()))
        if moments >= 1:
            dc = d - torch.linalg.vecdot(p, d).unsqueeze(-1)
            add("dd", torch.linalg.vecdot(p, dc.square()))
        if moments >= 2:
            yc = y - torch.linalg.vecdot(p, y).unsqueeze(-1)
            add("dy", torch.linalg.vecdot(p, dc * yc))
            add("yy", torch.linalg.vecdot(p, yc.square()))
        if moments >= 3:
            add("xx", torch.linalg.vecdot(p, (dc + yc).square()))
    return _Family(
        logs,
        *(tot[k] for k in ("h", "kl")),
        part_h,
        part_kl,
        *(tot[k] for k in ("dd", "dy", "yy", "xx", "size")),
    )


def _residual(fam: _Family, eps: Tensor, exact: bool, dlogkl_dv: Tensor) -> tuple[Tensor, Tensor]:
    r"""$F = \log(\mathrm{KL}/\epsilon)$ and $dF/dv$ from the family at $v$, with $F = 0$ where
    the KL is within its rounding of $\epsilon$ (``exact``) or within
    $[\epsilon e^{-\delta}, \epsilon]$ (else): that is a root, on either side. Where the KL is
    below its rounding, F uses the rounding (still < 0) and a zero slope (bisection)."""
    tiny = torch.finfo(eps.dtype).tiny
    noise = _ACCEPT_ULPS * torch.finfo(eps.dtype).eps
    noise = noise * (2.0 * fam.entropy.abs() + fam.kl.abs() + fam.size + 1.0)
    resolved = fam.kl > noise
    kl = torch.maximum(fam.kl, noise).clamp_min(tiny)
    # exact=False aims at the middle of its band, so that steps from either side stop early
    val = kl.log() - eps.log() + (0.0 if exact else 0.5 * INEXACT_RTOL)
    if exact:
        done = (fam.kl - eps).abs() <= noise
    else:
        done = ((fam.kl <= eps + noise) & (fam.kl >= eps * math.exp(-INEXACT_RTOL))) | (
            (fam.kl - eps).abs() <= noise
        )
    val = torch.where(done, torch.zeros_like(val), val)
    # where the KL is below its rounding its slope is noise: a zero slope makes the step leave
    # the bracket, so that it bisects (a Newton step from a nearly flat KL, e.g. of saturated
    # logits near t = 1, can land far inside that region)
    return val, torch.where(resolved, dlogkl_dv / kl, torch.zeros_like(kl))


def _solve(fn, lo: Tensor, start: Tensor, live: Tensor) -> Tensor:
    """Safeguarded Newton steps on ``fn`` in ``[lo, 0]`` from ``start``: the last iterate where
    it is a root (F = 0, see `_residual()`), else the bracket's feasible end. Rows that are not
    ``live`` (solved along below `COMPACT_MIN_ROWS` rows, and discarded) have no root and must
    not hold back the early stop of the others."""
    steps = SOFTMAX_KL_NEWTON_STEPS
    tol = torch.where(live, torch.zeros_like(lo), torch.full_like(lo, math.inf))
    v, lo, converged = bracketed_newton(
        fn, lo, torch.zeros_like(lo), steps, feasible_end=True, tol=tol, start=start
    )
    if is_plain_eager(v) and bool(converged.all()):
        return v
    val, _ = fn(v)
    return torch.where(converged | (val == 0), v, lo)


def _kl_root(
    d: Tensor, y: Tensor, eps: Tensor, live: Tensor, sizes: tuple[int, ...], exact: bool
) -> Tensor:
    """Case 3: $v = \\log t$ with $\\mathrm{KL}(p_t\\|q) = \\epsilon$, $p_t \\propto r^t
    q^{1-t}$, never on the infeasible side beyond the rounding. No autograd."""
    dtype = d.dtype
    tiny = torch.finfo(dtype).tiny
    d_parts, y_parts = _groups(d, sizes), _groups(y, sizes)
    one = torch.ones_like(eps)

    def fn(v: Tensor) -> tuple[Tensor, Tensor]:
        t = v.exp()
        fam = _family(t, one, d_parts, y_parts, moments=1)
        return _residual(fam, eps, exact, t.square() * fam.var_d)  # dKL/dlog t = t^2 Var_p(d)

    lin = quad = torch.zeros_like(eps)
    for part in d_parts:  # the range of d per factor
        delta = part.amax(-1) - part.amin(-1)
        lin, quad = lin + _total(delta, eps.dim()), quad + _total(delta.square(), eps.dim())
    t_lo = torch.maximum(eps / lin.clamp_min(tiny), (8.0 * eps / quad.clamp_min(tiny)).sqrt())
    lo = t_lo.clamp(tiny, 1.0).log().clamp_min(log_floor(dtype))
    # the second-order guess KL ~ t^2 Var_q(d) / 2 starts the steps where it is feasible
    var_q = _family(torch.zeros_like(eps), one, d_parts, y_parts, moments=1).var_d
    guess = (0.5 * ((2.0 * eps).log() - var_q.clamp_min(tiny).log())).clamp(max=0.0)
    # where it is not (a peaked q: the KL grows like exp(-Delta (1 - t)), not like t^2), the
    # first step is Newton's from t = 1, where F > 0
    feasible_guess = (fn(guess)[0] <= 0) & (guess > lo)
    lo = torch.where(feasible_guess, guess, lo)
    start = torch.where(feasible_guess, guess, torch.zeros_like(guess))
    return _solve(fn, lo, start, live)


def _geometric(t: Tensor, d: Tensor, y: Tensor) -> Tensor:
    """Logits $\\log q + t d$ of $m_t \\propto r^t q^{1-t}$."""
    return y + t.unsqueeze(-1) * d


def _both_root(
    d: Tensor,
    y: Tensor,
    eps: Tensor,
    beta: Tensor,
    start: Tensor,
    live: Tensor,
    sizes: tuple[int, ...],
    exact: bool,
) -> Tensor:
    """Case 4: $v = \\log t$ with $\\mathrm{KL}(p(t)\\|q) = \\epsilon$, $p(t)$ the tempered
    projection of $m_t$ onto $\\mathcal H \\ge \\beta$. No autograd."""
    tiny = torch.finfo(d.dtype).tiny
    d_parts, y_parts = _groups(d, sizes), _groups(y, sizes)

    def fn(v: Tensor) -> tuple[Tensor, Tensor]:
        t = v.exp()
        s = tempered_temperature(_geometric(t, d, y), beta, sizes)
        a = s * t
        fam = _family(a, s, d_parts, y_parts, moments=2)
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
        return _residual(fam, eps, exact, t * (gk1 * (ds * t + s) + gk2 * ds))

    return _solve(fn, torch.full_like(d[..., 0], log_floor(d.dtype)), start, live)


def _may_hold(mask: Tensor) -> bool:
    """Whether any row of ``mask`` may be True: read in plain eager mode (skipping a solve no
    row needs), assumed under ``torch.func`` transforms and ``torch.compile``."""
    return not is_plain_eager(mask) or bool(mask.any())


class _Multipliers(PositionalFunction):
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
        at_r = _family(torch.ones_like(eps), torch.ones_like(eps), d_parts, y_parts, moments=0)
        need_kl = at_r.kl > eps
        need_h = at_r.entropy < beta
        # derived from the data (under vmap eps and beta may be unbatched): it tells on_rows and
        # the root finder whether they run eagerly
        zero = torch.zeros_like(at_r.kl)
        ones = torch.ones_like(zero)
        if not _may_hold(need_kl | need_h):
            return ones, ones, zero
        # case 2: the tempered projection of r, valid where its KL to q is within the ball
        s, ok_h = ones, need_h
        if _may_hold(need_h):
            s = tempered_temperature(x, beta, sizes)
            ok_h = need_h & (_family(s, s, d_parts, y_parts, moments=0).kl <= eps)
        # case 3: the geometric interpolation, valid where its entropy is above the bound
        live_kl = need_kl & ~ok_h
        v_kl, ok_kl = zero, live_kl
        if _may_hold(live_kl):
            v_kl = on_rows(
                live_kl,
                zero,
                lambda d, y, e, live: _kl_root(d, y, e, live, sizes, exact),
                d,
                y,
                eps,
                live_kl,
            )
            h_kl = _family(v_kl.exp(), ones, d_parts, y_parts, moments=0).entropy
            ok_kl = live_kl & (h_kl >= beta)
        t_kl = v_kl.exp()
        both = (need_kl | need_h) & ~ok_h & ~ok_kl
        # case 4, from the case-3 root where it exists (else t = 1)
        t_both, s_both = ones, ones
        if _may_hold(both):
            v_both = on_rows(
                both,
                zero,
                lambda d, y, e, b, v0, live: _both_root(d, y, e, b, v0, live, sizes, exact),
                d,
                y,
                eps,
                beta,
                v_kl,
                both,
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
    h = _family(zeros, ones, _groups(torch.zeros_like(y), sizes), _groups(y, sizes), 0).entropy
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
    # the solve runs in float64: a float32 KL of eps = 1e-2 is noise where q's log-probabilities
    # reach -1e3 (terms of that size), and the bounds must hold on the float32 result too
    x64, y64 = (
        _as_solve_dtype(x, logits, sizes, batch),
        _as_solve_dtype(y, q_log_probs, sizes, batch),
    )
    # a float32 bound of log N is rounded up: it is log N
    b64 = b.double().clamp(max=sum(math.log(k) for k in sizes))
    a, c, case = _Multipliers.apply(x64, y64, e.double(), b64, sizes, bool(exact))
    out = _log_softmax_parts(a.unsqueeze(-1) * (x64 - y64) + c.unsqueeze(-1) * y64, sizes)
    return torch.where((case == 0).unsqueeze(-1), x, out.to(x.dtype))


def _as_solve_dtype(t: Tensor, raw: Tensor, sizes: tuple[int, ...], batch) -> Tensor:
    """``t`` (log-probabilities of ``raw``) in float64, normalised again in float64."""
    if t.dtype == torch.float64:
        return t
    return _log_softmax_parts(raw.double(), sizes).expand(*batch, t.shape[-1])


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
    fam = _family(ones, ones, _groups(x - y, sizes), _groups(y, sizes), moments=0)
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

    Examples:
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
