r"""The tempered soft-max: the KL (I-)projection of a categorical onto an entropy bound.

For $r = \operatorname{softmax}(z)$ and a bound $\beta$, the I-projection
$\arg\min_p \mathrm{KL}(p\|r)$ subject to $\mathcal H(p) \ge \beta$ has the Lagrangian
$\sum_i p_i\log p_i - \sum_i p_i\log r_i - \lambda(\mathcal H(p) - \beta)$, whose stationary point
is $p \propto r^{1/\tau}$, $\tau = 1 + \lambda \ge 1$: the tempered soft-max

$$
p = \operatorname{softmax}(s\,z), \qquad s = 1/\tau \in (0, 1],
$$

with $s = 1$ where $\mathcal H(r) \ge \beta$ (the identity) and otherwise the root of
$\mathcal H(\operatorname{softmax}(s z)) = \beta$, so the result lies **on** the bound. The root is
unique: with $p_s = \operatorname{softmax}(s z)$, $d\mathcal H/ds = -s\operatorname{Var}_{p_s}(z) <
0$ for non-constant z, and $\mathcal H(p_0) = \log n$. Unlike the mixture of Sec. 6, the map depends
on the logits only through their direction where it is active: $p$ is invariant to the scale of
z, so making r more peaked does not lower the projected policy's entropy, and a saturated r
(logits of $\pm 10^4$) still projects to a policy on the bound that follows the logits' order.

**Products of categoricals** (several action dimensions, ``MultiDiscrete`` or ``MultiBinary``):
for $r = \prod_g r_g$ the bound is on the entropy of the whole distribution,
$\sum_g \mathcal H(p_g) \ge \beta$. The same Lagrangian gives $p_g \propto r_g^{1/\tau}$ with
**one shared** $\tau$ for all factors (the projection of a product is a product), and the total
entropy is again decreasing in s. A Bernoulli factor with logit x is the two-category soft-max
of $(0, x)$, tempered to logit $s x$.

**The root.** Safeguarded Newton steps (`bracketed_newton`) on
$\log(\log N - \mathcal H) = \log(\log N - \beta)$ in $v = \log s$,
$\log N = \sum_g\log n_g$, which is close to linear in v at both ends
($\log N - \mathcal H = \mathrm{KL}(p_s\|u) \approx s^2\operatorname{Var}_u(z)/2$ near 0). The
bracket's lower end is feasible: $\mathrm{KL}(p_s\|u) \le \min(s\Delta, s^2\Delta^2/8)$ summed over
the factors, $\Delta_g$ the range of $z_g$ (the log-partition function of a variable of range
$\Delta$ has curvature at most $\Delta^2/4$).

**Derivatives** (implicit function theorem, in closed form): with
$V = \sum_g\operatorname{Var}_{p_g}(z_g)$ and $m_g = \mathbb E_{p_g}[z_g]$,
$\partial s/\partial z_i = -s\,p_i(z_i - m_{g(i)})/V$ and $\partial s/\partial\beta = -1/(sV)$ where
the bound is active, 0 elsewhere. The backward is built from differentiable ops on the saved
input and output, so second derivatives (TRPO's Fisher-vector products) are exact too.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import torch
from torch import Tensor

from ._numerics import PositionalFunction, bracketed_newton, log_floor, on_rows
from ._support import (
    Projection,
    check_sizes,
    groups,
    log_support,
    project,
    sum_factors,
    unless_bound_holds,
    where_allowed,
)
from .validation import is_plain_eager

_ACCEPT_ULPS = 8.0
r"""A root is converged where the residual of $\log(\mathrm{KL}/\mathcal H) = \log((\log N -
\beta)/\beta)$ is within 8 ulp of the size of its terms, $|\log(\log N - \beta)| + |\log\beta|$,
plus $\log N/(\log N - \beta)$ (at least 1): the rounding of F, not 8 ulp of 1. The last term is
the cancellation in $\mathrm{KL} = \log N - \mathcal H$ near the largest entropy; in entropy
units it is 8 ulp of $\log N$."""

TEMPERED_NEWTON_STEPS: dict[torch.dtype, int] = {torch.float64: 16, torch.float32: 11}
"""Newton steps of the temperature root at most, by dtype (other dtypes: the float32 count),
the first from the second-order guess; in eager mode the solve stops as soon as every row has
converged (typically after 3-6 steps).
Chosen from a sweep over n = 2..1000 categories, logits of scale 0.1..1e4 and bounds from 0.01 to
1 - 1e-9 of log n: with these counts every float64 entropy is within 3e-14 of the bound, float32
within 4e-6 (its rounding) for logits up to 10 in size (13 float64 steps were enough for 9347
active rows of logits up to 1e4 but left one row of 91 logits of 1e4 at 3.7e-12 inside, found by
a property test; 16 land it, and rows that converge earlier stop earlier); a row that does not
converge keeps the feasible end of its bracket. In float32 with logits of 1e4 the rounding of F
can stall Newton there: measured over 16 x 2100 rows (n = 2..200, random bounds), 36 active rows
landed more than 1e-5 nats inside the bound, the worst 7e-3 inside; every row satisfied the
bound."""


def _masks(allowed: Tensor | None, sizes: tuple[int, ...]) -> list[Tensor | None]:
    """The factors of ``allowed`` as `groups()` splits the logits (``None`` for each without a
    mask)."""
    if allowed is not None:
        return groups(allowed, sizes)
    return [None] * (1 if len(set(sizes)) == 1 else len(sizes))


def _part_entropy(p: Tensor, log_p: Tensor, allowed: Tensor | None) -> Tensor:
    r"""$\mathcal H(p) = -\sum_i p_i\log p_i$ over the last dimension from both forms of p
    (a masked entry, where $\log p_i = -\infty$, adds 0)."""
    return -torch.linalg.vecdot(p, where_allowed(log_p, allowed, 0.0))


def _moments(
    s: Tensor, parts: list[Tensor], masks: list[Tensor | None], entropy: bool = True
) -> tuple[Tensor | None, Tensor, list[tuple[Tensor, Tensor]]]:
    r"""At temperature 1/s: the total entropy $\sum_g \mathcal H(p_g)$ (``None`` without
    ``entropy``), the total variance $\sum_g \operatorname{Var}_{p_g}(z_g)$ (each ``[...]``) and,
    per part, $p_g$ and the centred logits $z_g - \mathbb E_{p_g}[z_g]$ ($p_g$ is 0 on masked
    entries, where the parts hold 0). The solve calls it once per Newton step and the backward
    once (without the entropy): few ops, no allocation beyond them."""
    total = variance = None
    terms = []
    for z, allowed in zip(parts, masks, strict=True):
        scale = s.reshape(s.shape + (1,) * (z.dim() - s.dim()))
        log_p = torch.log_softmax(where_allowed(scale * z, allowed, -math.inf), dim=-1)
        p = log_p.exp()
        centred = z - torch.linalg.vecdot(p, z).unsqueeze(-1)
        var = sum_factors(torch.linalg.vecdot(p, centred.square()), s.dim())
        variance = var if variance is None else variance + var
        if entropy:
            h = sum_factors(_part_entropy(p, log_p, allowed), s.dim())
            total = h if total is None else total + h
        terms.append((p, centred))
    return total, variance, terms


def _entropy(parts: list[Tensor], masks: list[Tensor | None], batch_dims: int) -> Tensor:
    r"""The total entropy $\sum_g \mathcal H(\operatorname{softmax}(z_g))$ at $s = 1$, ``[...]``:
    the bound test of the forward (`_moments` at s = 1 without the variance)."""
    total = None
    for z, allowed in zip(parts, masks, strict=True):
        log_p = torch.log_softmax(where_allowed(z, allowed, -math.inf), dim=-1)
        h = sum_factors(_part_entropy(log_p.exp(), log_p, allowed), batch_dims)
        total = h if total is None else total + h
    return total


def _ranges(
    parts: list[Tensor], masks: list[Tensor | None], batch: torch.Size
) -> tuple[Tensor, Tensor, Tensor]:
    r"""$\sum_g\Delta_g$, $\sum_g\Delta_g^2$ ($\Delta_g$ the range of the allowed $z_g$) and
    $\sum_g \operatorname{Var}_{u_g}(z_g)$ under the uniform distribution on the allowed
    categories, each ``[...]``."""
    if len(parts) == 1 and masks[0] is None:  # one part, nothing masked: no zeros to add to
        z, dims = parts[0], len(batch)
        delta = z.amax(-1) - z.amin(-1)
        var = z.var(-1, unbiased=False)
        return (
            sum_factors(delta, dims),
            sum_factors(delta.square(), dims),
            sum_factors(var, dims),
        )
    lin = torch.zeros(batch, dtype=parts[0].dtype, device=parts[0].device)
    quad = torch.zeros_like(lin)
    var_u = torch.zeros_like(lin)
    for z, allowed in zip(parts, masks, strict=True):
        top = where_allowed(z, allowed, -math.inf).amax(-1)
        delta = top - where_allowed(z, allowed, math.inf).amin(-1)
        if allowed is None:
            var = z.var(-1, unbiased=False)
        else:
            k = allowed.sum(-1).to(z.dtype)
            centred = z - (z.sum(-1) / k).unsqueeze(-1)  # z is 0 on masked entries
            var = where_allowed(centred.square(), allowed, 0.0).sum(-1) / k
        lin = lin + sum_factors(delta, len(batch))
        quad = quad + sum_factors(delta.square(), len(batch))
        var_u = var_u + sum_factors(var, len(batch))
    return lin, quad, var_u


@functools.lru_cache(maxsize=16)
def _two_category_root(beta: float, device: torch.device) -> float:
    r"""$x^* > 0$ with $\mathcal H(\operatorname{softmax}((0, x^*))) = \beta$: the solve itself on
    the row $(0, 10^3)$ in float64 (its entropy underflows to 0, so the root lies below s = 1);
    cached, since a policy's bound changes once per iteration."""
    dtype = torch.float64
    z = torch.tensor([[0.0, 1e3]], dtype=dtype, device=device)
    b = torch.tensor([beta], dtype=dtype, device=device)
    active = torch.ones(1, dtype=torch.bool, device=device)
    v = _temperature_root(z, b, (2,), active, None, two_category_start=False)
    return 1e3 * v.exp().item()


def _two_category_start(
    z: Tensor, beta: Tensor, sizes: tuple[int, ...], active: Tensor, allowed: Tensor | None
) -> Tensor | None:
    r"""The root for two categories and one bound for all rows, or ``None``.

    With two categories the entropy depends on the logits only through $s|z_1 - z_0|$, so every
    active row has $s = x^*/|z_1 - z_0|$ for the one $x^*$ of the bound (`_two_category_root()`);
    the solve accepts it where F is within its tolerance there, as it accepts a Newton iterate,
    and solves as usual otherwise (rounding of $s z_i$ when the logits share a large offset).
    Plain eager only (it reads the bound); 0 where inactive."""
    if sizes != (2,) or allowed is not None or not is_plain_eager(z) or beta.numel() == 0:
        return None
    if beta.numel() > 1 and any(beta.stride()):  # one bound per row
        return None
    x = _two_category_root(float(beta.reshape(-1)[0]), z.device)
    gap = (z[..., 1] - z[..., 0]).abs()
    return torch.where(active, math.log(x) - gap.log(), 0.0)


def _temperature_root(
    z: Tensor,
    beta: Tensor,
    sizes: tuple[int, ...],
    active: Tensor,
    allowed: Tensor | None,
    two_category_start: bool = True,
) -> Tensor:
    """$v = \\log s$ with the total entropy of ``softmax(s z_g)`` equal to ``beta`` where
    ``active`` (else 0), never on the infeasible side. No autograd."""
    dtype = z.dtype
    tiny = torch.finfo(dtype).tiny
    log_n = log_support(allowed, sizes, z)
    gap = (log_n - beta).clamp_min(0.0)
    log_target = gap.clamp_min(tiny).log()
    steps = TEMPERED_NEWTON_STEPS.get(dtype, TEMPERED_NEWTON_STEPS[torch.float32])
    accept = _ACCEPT_ULPS * torch.finfo(dtype).eps  # |log KL - log target| of a converged root

    start = _two_category_start(z, beta, sizes, active, allowed) if two_category_start else None

    def solve(
        z: Tensor,
        beta: Tensor,
        gap: Tensor,
        log_target: Tensor,
        live: Tensor,
        start: Tensor,
        allowed: Tensor | None = None,
        log_n: float | Tensor = log_n,
    ) -> Tensor:
        parts = groups(z, sizes)
        masks = _masks(allowed, sizes)
        # log(KL / H) = log((log N - beta) / beta): close to linear in log s where s is small
        # (KL ~ s^2 Var / 2) and where H is small (-log H ~ s times a logit gap); each side is
        # resolved where it is small, so a bound near 0 or near log N is found as well
        log_beta = beta.clamp_min(tiny).log()
        log_ratio = log_target - log_beta

        def fn(v: Tensor) -> tuple[Tensor, Tensor]:
            s = v.exp()
            h, var, _ = _moments(s, parts, masks)
            kl = (log_n - h).clamp_min(tiny)  # KL(p_s || uniform on the allowed outcomes)
            h = h.clamp_min(tiny)
            # d log KL / d log s = s (s Var) / KL and d log H / d log s = -s (s Var) / H
            slope = s.square() * var * (kl.reciprocal() + h.reciprocal())
            return kl.log() - h.log() - log_ratio, slope

        # F's terms are logs of the size of log(KL) and log(H) at the root: their rounding, not
        # 8 ulp of 1, is what F can resolve (a bound of 1e-48 has log H = -110, F is noisy at 1e-14)
        terms = log_target.abs() + log_beta.abs() + log_n * (-log_target).exp()
        tol = accept * terms.clamp_min(1.0)
        # rows where the bound holds have no root below s = 1; below COMPACT_MIN_ROWS they are
        # solved along (and discarded), and must not hold back the early stop of the others
        tol = torch.where(live, tol, torch.full_like(tol, math.inf))
        if exact_start:  # the root of two categories from that of one bound (see below)
            # F there from the closed-form entropy of two categories (bernoulli_entropy of the
            # logit gap of the rounded s z, which is what a consumer's log_softmax sees)
            sz = start.exp().unsqueeze(-1) * z
            h0 = bernoulli_entropy((sz[..., 1] - sz[..., 0]).unsqueeze(-1))
            kl0 = (log_n - h0).clamp_min(tiny)
            if bool(((kl0.log() - h0.clamp_min(tiny).log() - log_ratio).abs() <= tol).all()):
                return start  # accepted as a converged Newton iterate is
        lin, quad, var_u = _ranges(parts, masks, z.shape[:-1])
        s_lo = torch.maximum(gap / lin.clamp_min(tiny), (8.0 * gap / quad.clamp_min(tiny)).sqrt())
        lo = s_lo.clamp(tiny, 1.0).log().clamp_min(log_floor(dtype))
        # the second-order guess KL ~ s^2 Var_u(z) / 2, where it is feasible
        guess = 0.5 * ((2.0 * gap).clamp_min(tiny).log() - var_u.clamp_min(tiny).log())
        # the first step starts from it (its value then tightens the bracket on one side)
        guess = torch.maximum(guess.clamp(max=0.0), lo)
        v, lo, converged = bracketed_newton(
            fn, lo, torch.zeros_like(lo), steps, feasible_end=True, tol=tol, start=guess
        )
        # the last iterate where it converged (to the rounding of F, on either side), else the
        # bracket's feasible end: the bound holds even where the steps did not converge
        if is_plain_eager(v) and bool(converged.all()):
            return v
        val, slope = fn(v)
        # a root approached from the right stops a rounding error past it: one Newton step
        # aimed at twice that error to the left lands on the feasible side; at least one ulp, or
        # a step below v's resolution leaves v where it was (float32, logits of 1e4: F = 1 ulp
        # past the root, the step half an ulp of v) and the solve fell back to the bracket's end
        step = v - 2.0 * val.abs() / slope
        nudged = torch.minimum(step, torch.nextafter(v, torch.full_like(v, -math.inf)))
        ok = torch.nan_to_num(fn(nudged)[0], nan=1.0) <= 0
        return torch.where(converged | (val <= tol), v, torch.where(ok, nudged, lo))

    exact_start = start is not None
    rows = (z, beta, gap, log_target, active, torch.zeros_like(gap) if start is None else start)
    if allowed is not None:
        rows = (*rows, allowed, log_n)
    if not is_plain_eager(z):
        return on_rows(active, torch.zeros_like(gap), solve, *rows)
    # no autograd and no transform: inference mode skips the version counters and view tracking
    # of every op of the solve (about 15% of its CPU time, measured on 64 rows); the clone
    # gives a normal tensor back
    with torch.inference_mode():
        v = on_rows(active, torch.zeros_like(gap), solve, *rows)
    return v.clone()


class _Temperature(PositionalFunction):
    r"""$(z, \beta) \mapsto (s, \text{active})$, the inverse temperature of the projection (1
    where inactive) and where the bound is active, for logits ``z`` that are 0 where ``allowed``
    is False (masked).

    Backward: $\bar z_i = -\bar s\, s\, p_i (z_i - m_{g(i)})/V$, $\bar\beta = -\bar s/(sV)$ where
    active, from differentiable ops on the saved $z$ and $s$ (double backward is exact); 0 on
    masked entries, where $p_i = 0$.
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(
        z: Tensor, beta: Tensor, sizes: tuple[int, ...], allowed: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        parts, masks = groups(z, sizes), _masks(allowed, sizes)
        active = _entropy(parts, masks, z.dim() - 1) < beta
        v = _temperature_root(z, beta, sizes, active, allowed)
        return torch.where(active, v.exp(), torch.ones_like(v)), active

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        z, beta, sizes, allowed = inputs
        s, active = output
        ctx.sizes = sizes
        ctx.mark_non_differentiable(active)
        ctx.save_for_backward(z, beta, s, allowed, active)

    @staticmethod
    def backward(ctx, g_s: Tensor, _g_active: None):
        z, beta, s, allowed, active = ctx.saved_tensors
        sizes = ctx.sizes
        parts, masks = groups(z, sizes), _masks(allowed, sizes)
        _, var, terms = _moments(s, parts, masks, entropy=False)
        # where s V vanishes (a bound at log N: the uniform distribution for any logits) the
        # derivatives are 0; safe operands keep the unselected branch finite
        live = active & (s * var > torch.finfo(z.dtype).tiny ** 0.5)
        s_safe = torch.where(live, s, torch.ones_like(s))
        var_safe = torch.where(live, var, torch.ones_like(var))
        # ds/dbeta = -1/(s V) and ds/dz_i = -s p_i (z_i - m) / V
        g_beta = None
        if ctx.needs_input_grad[1]:
            g_beta = torch.where(live, -g_s / (s_safe * var_safe), torch.zeros_like(g_s))
        coef = torch.where(live, -g_s * s_safe / var_safe, torch.zeros_like(g_s))
        grads = [
            coef.reshape(s.shape + (1,) * (p.dim() - s.dim())) * p * centred for p, centred in terms
        ]
        return _side_by_side(grads, sizes), g_beta, None, None


def _side_by_side(parts: list[Tensor], sizes: tuple[int, ...]) -> Tensor:
    """The inverse of `groups()`: the factors' entries ``[..., N]``."""
    if len(sizes) == 1:
        return parts[0]
    if len(set(sizes)) == 1:
        return parts[0].flatten(-2)  # back from [..., G, n]
    return torch.cat(parts, dim=-1)


def tempered_projection(
    logits: Tensor, beta: Tensor, sizes: tuple[int, ...], allowed: Tensor | None
) -> tuple[Tensor, Tensor]:
    r"""``(log softmax(s z_g) side by side, s)``: the tempered projection and its inverse
    temperature per row, for logits that are ``-inf`` exactly where ``allowed`` is False (the
    `projection_layers.softmax.METHODS` entry; the public forms check their arguments first)."""
    z = where_allowed(logits, allowed, 0.0)
    batch = torch.broadcast_shapes(z.shape[:-1], beta.shape)
    if allowed is not None:
        allowed = allowed.expand(*batch, z.shape[-1])
    s, _ = _Temperature.apply(z.expand(*batch, z.shape[-1]), beta.expand(batch), sizes, allowed)
    scaled = where_allowed(s.unsqueeze(-1) * z, allowed, -math.inf)
    log_p = [torch.log_softmax(t, dim=-1) for t in groups(scaled, sizes)]
    return _side_by_side(log_p, sizes), s


def tempered_temperature(
    logits: Tensor, min_entropy: float | Tensor, sizes: Sequence[int] | None = None
) -> Tensor:
    r"""The inverse temperature $s \in (0, 1]$ of the tempered projection, per row ``[...]``.

    Args:
        logits: ``[..., N]``; with ``sizes``, the factors' logits side by side; ``-inf`` marks a
            masked action.
        min_entropy: $\beta \le \sum_g \log k_g$ ($k_g$ the allowed categories of factor g),
            float or tensor broadcasting with ``logits[..., 0]``.
        sizes: the factors' category counts (default: one factor of N).

    Returns:
        The inverse temperature per row ``[...]``, 1 where the bound holds, else the root $s$
            of $\sum_g\mathcal H(\operatorname{softmax}(s z_g)) = \beta$.
    """
    sizes = check_sizes(sizes, logits.shape[-1])
    return project(tempered_projection, logits, min_entropy, sizes)[1]


def tempered_softmax_projection(
    logits: Tensor, min_entropy: float | Tensor, sizes: Sequence[int] | None = None
) -> Tensor:
    r"""Log-probabilities of the tempered soft-max $\operatorname{softmax}(s z_g)$ of every factor,
    side by side ``[..., N]``, with total entropy $\ge \beta$, on the bound where it is active and
    ``log_softmax(logits)`` (per factor) where it holds. A masked action (logit ``-inf``) keeps
    probability 0.

    Args:
        logits: ``[..., N]`` (or log-probabilities: the result is the same).
        min_entropy: $\beta \le \sum_g\log k_g$, $k_g$ the allowed categories of factor g.
        sizes: the factors' category counts (``MultiDiscrete``); default one factor.

    Raises:
        ValueError: for a bound that is not finite or above $\sum_g \log k_g$, or sizes that do
            not sum to N.
    """
    sizes = check_sizes(sizes, logits.shape[-1])
    return project(tempered_projection, logits, min_entropy, sizes)[0]


def _bernoulli_pairs(logits: Tensor) -> Tensor:
    """Each Bernoulli logit x as the two-category logits (0, x), side by side ``[..., 2n]``; a
    certain bit (x = +inf) as (-inf, 0), so that its impossible outcome is a masked category."""
    certain = torch.isposinf(logits)
    zero = torch.zeros_like(logits)
    first = torch.where(certain, -math.inf, zero)
    return torch.stack([first, torch.where(certain, zero, logits)], dim=-1).flatten(-2)


def bernoulli_projection(
    fn: Projection, logits: Tensor, min_entropy: float | Tensor
) -> tuple[Tensor, Tensor]:
    r"""``(projected logits, weight)`` of independent Bernoulli factors by a soft-max projection
    ``fn`` of their two-category pairs: each bit's log-odds $\log p_1 - \log p_0$ after it (the
    tempered one gives $s x$); a certain bit (x = +-inf) stays certain and passes no gradient."""
    pairs = _bernoulli_pairs(logits)
    log_p, weight = project(fn, pairs, min_entropy, (2,) * logits.shape[-1])
    log_p = log_p.unflatten(-1, (-1, 2))
    return log_p[..., 1] - log_p[..., 0], weight


def bernoulli_temperature(logits: Tensor, min_entropy: float | Tensor) -> Tensor:
    r"""The shared inverse temperature $s \in (0, 1]$ of `tempered_bernoulli_projection()`, per
    row ``[...]``: 1 where the total entropy of the Bernoulli factors with logits ``[..., n]`` is
    at least $\beta \le n\log 2$, else the root of $\sum_k \mathcal H(\sigma(s x_k)) = \beta$
    (each factor the two-category soft-max of $(0, x_k)$; a bit with logit $\pm\infty$ is
    certain, has entropy 0 and lowers the limit by $\log 2$).

    Raises:
        ValueError: for a bound that is not finite or above $k\log 2$, k the bits that are not
            certain.
    """
    return bernoulli_projection(tempered_projection, logits, min_entropy)[1]


def tempered_bernoulli_projection(logits: Tensor, min_entropy: float | Tensor) -> Tensor:
    r"""Logits $s x$ of independent Bernoulli factors with logits ``x [..., n]`` (``MultiBinary``),
    tempered with one shared $s$ so that the total entropy is $\ge \beta$ (on the bound where it
    is active; ``logits`` unchanged where it holds). A bit with logit $\pm\infty$ (masked) stays
    certain.

    Args:
        logits: Bernoulli logits ``[..., n]`` (the log-odds of each bit).
        min_entropy: $\beta \le k\log 2$, k the bits that are not certain.

    Raises:
        ValueError: for a bound that is not finite or above $k\log 2$.
    """
    return bernoulli_projection(tempered_projection, logits, min_entropy)[0]


def bernoulli_lowest_entropy(logits: Tensor) -> float:
    """The smallest total entropy of the Bernoulli factors over the rows of ``logits [..., n]``,
    as a float, without gradient: the bound test of `bernoulli_projected_logits()`."""
    x = logits.detach() if logits.requires_grad else logits
    return bernoulli_entropy(x).min().item()


def bernoulli_projected(
    fn: Projection, logits: Tensor, min_entropy: float
) -> tuple[Tensor, Tensor]:
    """``(logits, 1)`` where the bound holds in every row (the same tensor), else
    `bernoulli_projection()`: the per-step form, with the weight of the method per row."""
    sizes = (2,) * logits.shape[-1]
    return unless_bound_holds(
        logits,
        min_entropy,
        sizes,
        bernoulli_lowest_entropy,
        lambda x, b: bernoulli_projection(fn, x, b),
    )


def bernoulli_projected_logits(logits: Tensor, min_entropy: float) -> Tensor:
    r"""Logits of the projection of independent Bernoulli factors: ``logits`` itself (the same
    tensor) if their total entropy is $\ge \beta$ in every row, where the projection is the
    identity, else `tempered_bernoulli_projection()`.

    The Bernoulli twin of
    [`softmax_projected_logits()`][projection_layers.softmax.softmax_projected_logits], for a
    policy's per-step call: one cheap test without a graph, the projection only where the bound
    binds somewhere (same values and first and second derivatives, since the projection selects
    $s = 1$ where the bound holds). Not for ``torch.compile`` (the test reads the data).

    Args:
        logits: Bernoulli logits ``[..., n]``.
        min_entropy: $\beta \le n\log 2$, one float for every row.

    Raises:
        ValueError: for a bound that is not finite or above the largest entropy.
        TypeError: if ``min_entropy`` is a tensor.
    """
    return bernoulli_projected(tempered_projection, logits, min_entropy)[0]


def bernoulli_entropy(logits: Tensor) -> Tensor:
    r"""Total entropy of independent Bernoulli factors with logits ``[..., n]``, ``[...]``:
    $\sum_k [\operatorname{softplus}(x_k) - x_k\sigma(x_k)]$, finite for any logits; a certain
    bit ($x_k = \pm\infty$) adds 0 (and passes no gradient)."""
    certain = torch.isinf(logits)
    x = torch.where(certain, 0.0, logits)
    h = torch.nn.functional.softplus(x) - x * torch.sigmoid(x)
    return torch.where(certain, 0.0, h).sum(-1)
