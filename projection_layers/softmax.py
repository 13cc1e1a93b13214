r"""Entropy bound for soft-max distributions (Sec. 6): the mixture with the uniform distribution.

For logits $z \in \mathbb R^n$ with probabilities $r = \operatorname{softmax}(z)$ and a
bound $\beta \le \log n$,

$$
g_\beta(z) = \begin{cases} r & \mathcal H(r) \ge \beta \\
\alpha r + (1-\alpha)\,u, \quad \alpha = \frac{\log n - \beta}{\log n - \mathcal H(r)} &
\text{otherwise}\end{cases}
$$

with u uniform. Since the entropy of a mixture is at least the mixture of the entropies,
$\mathcal H(g_\beta(z)) \ge \alpha\mathcal H(r) + (1-\alpha)\log n = \beta$; the inequality
is strict unless r = u, so where the bound is active the closed form lies strictly inside it.

**The exact variant** (``exact=True``, beyond the paper) takes the mixture weight that lands on
the bound. $\phi(\alpha) = \mathcal H(\alpha r + (1-\alpha)u)$ is concave ($\mathcal H$
is concave, the mixture affine) with its maximum $\phi(0) = \log n$, so it decreases on
[0, 1], strictly unless r = u ($\phi''(\alpha) = -\sum_i (r_i - 1/n)^2/p_i < 0$): the root of
$\phi(\alpha) = \beta$ is unique in $[\alpha_{cf}, 1)$, $\alpha_{cf}$ the closed
form. It is found by safeguarded Newton steps on $\log(\log n - \mathcal H(p)) = \log(\log n -
\beta)$ in $v = \log\alpha$ ($\log n - \mathcal H(p) = \mathrm{KL}(p\|u) \approx
\alpha^2\chi^2/2$ near 0), from $v_{lo} = \max(\log\alpha_{cf}, \frac12\log\frac{\log n -
\beta}{\chi^2(r\|u)})$, feasible since $\mathrm{KL}(p\|u) \le \chi^2(p\|u)$. Its derivatives
come from the implicit function theorem in closed form (a ``torch.autograd.Function`` built from
differentiable ops, so first and second derivatives are exact). Measured accuracy: float64 entropy
within ~1e-14 of $\beta$, float32 within ~4e-6.

**Numerics.** $\log r$ comes from ``log_softmax``, and $\alpha$ is capped 64 ulp below 1
(more of the uniform distribution only raises the entropy), so the mixture is at least
64 ulp / n and its log is finite, with finite first and second derivatives, for logits of
$\pm 10^4$, where r underflows.

A property of the mixture (not a bug): where it is active, making r more peaked lowers
$\mathcal H(r)$ and hence $\alpha$, so the projected probabilities can move against the logits
(z = [3, 0, 0, 0], beta = 1: raising a non-argmax action's log-probability pushes the argmax logit
up).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ._numerics import PositionalFunction, bracketed_newton, log_floor, newton_steps, on_rows
from ._support import (
    Projection,
    check_sizes,
    project,
    unless_bound_holds,
    where_allowed,
)
from .tempered import tempered_projection
from .validation import as_bound, rounding_slack


def softmax_entropy(logits: Tensor, sizes: Sequence[int] | None = None) -> Tensor:
    r"""Entropy $-\sum_i r_i\log r_i$ of ``softmax(logits)``, ``[...]``, in log space; with
    ``sizes``, the total entropy of independent factors whose logits lie side by side. Masked
    actions (logit ``-inf``) add 0 and pass no gradient."""
    if sizes is not None and len(tuple(sizes)) > 1:
        return sum(softmax_entropy(t) for t in torch.split(logits, list(sizes), dim=-1))
    log_p = torch.log_softmax(logits, dim=-1)
    return -(log_p.exp() * torch.where(torch.isneginf(log_p), 0.0, log_p)).sum(-1)


def softmax_min_entropy(logits: Tensor, sizes: Sequence[int] | None = None) -> float:
    r"""$\min_s \mathcal H(\operatorname{softmax}(z_s))$ over the rows of ``logits [..., n]``
    (with ``sizes``, of the factors' total entropy), as a float, without gradient: a cheap test
    of whether a bound binds anywhere in a batch; ``inf`` for an empty batch. A policy calls it
    once per environment step, so it records no graph and takes the fewest ops
    ($-r\log r$ by ``torch.special.entr``, 0 for a masked action)."""
    if logits.numel() == 0:
        return math.inf
    x = logits.detach() if logits.requires_grad else logits
    if sizes is not None and len(tuple(sizes)) > 1:
        parts = torch.split(x, list(sizes), dim=-1)
        h = sum(torch.special.entr(torch.softmax(t, dim=-1)).sum(-1) for t in parts)
        return h.min().item()
    h = torch.special.entr(torch.softmax(x, dim=-1))
    if x.numel() == x.shape[-1]:  # one row: a rollout step of one environment
        return h.sum().item()
    return h.sum(-1).min().item()


def mixture_alpha_cap(dtype: torch.dtype) -> float:
    """Largest mixture weight used: 1 - 64 ulp keeps log(1 - alpha) and 1/(1 - alpha) finite.

    Capping alpha below the closed form only mixes in more of the uniform distribution, which
    raises the entropy (it is non-increasing in alpha), so the bound still holds.
    """
    return 1.0 - 64 * torch.finfo(dtype).eps


def _uniform(allowed: Tensor | None, n: int, like: Tensor) -> tuple[float | Tensor, float | Tensor]:
    r"""$(u, \log k)$: the uniform distribution on the allowed actions (``1/n`` without a mask,
    else ``[..., n]``, 0 on masked entries) and the log of their number (per row with a mask)."""
    if allowed is None:
        return 1.0 / n, math.log(n)
    k = allowed.sum(-1, keepdim=True).to(like.dtype)
    return allowed.to(like.dtype) / k, k.squeeze(-1).log()


def _entropy_terms(logits: Tensor, allowed: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """``(log r, r, H(r))`` of ``r = softmax(logits)``, computed once for the test and the map."""
    log_r = torch.log_softmax(logits, dim=-1)
    r = log_r.exp()
    return log_r, r, -torch.linalg.vecdot(r, where_allowed(log_r, allowed, 0.0))


def _closed_form(
    logits: Tensor, beta: Tensor, sizes: tuple[int, ...], allowed: Tensor | None
) -> tuple[Tensor, Tensor]:
    r"""Sec. 6: $(\log(\alpha r + (1-\alpha)u), \alpha)$ where $\mathcal H(r) < \beta$, else
    $(\log r, 1)$; u uniform on the allowed actions.

    Safe operands: in rows where the bound holds the unselected mixture is evaluated at
    $\alpha = 1/2$, where it is positive, so its (zero) gradient is not $0/0$; on masked entries
    the log is taken of 1 and replaced by ``-inf``. Where it is active, $\alpha \le$
    `mixture_alpha_cap()` keeps the mixture at least 64 ulp / n, so its log and derivatives are
    finite even where r underflows (logits of $\pm 10^4$).
    """
    log_r, r, entropy = _entropy_terms(logits, allowed)
    u, log_n = _uniform(allowed, r.shape[-1], r)
    active = entropy < beta
    gap = torch.where(active, log_n - entropy, torch.ones_like(entropy))
    alpha = ((log_n - beta) / gap).clamp(0.0, mixture_alpha_cap(r.dtype))
    alpha = torch.where(active, alpha, torch.full_like(alpha, 0.5))
    mixed = torch.addcmul((1.0 - alpha.unsqueeze(-1)) * u, alpha.unsqueeze(-1), r)
    mixed = where_allowed(where_allowed(mixed, allowed, 1.0).log(), allowed, -math.inf)
    out = torch.where(active.unsqueeze(-1), mixed, log_r)
    return out, torch.where(active, alpha, torch.ones_like(alpha))


def _mixture(log_alpha: Tensor, r: Tensor, u: float | Tensor) -> Tensor:
    r"""$p = \alpha r + (1-\alpha)u$ from $\log\alpha$, floored at ``tiny``."""
    alpha = log_alpha.exp().unsqueeze(-1)
    rest = -torch.expm1(log_alpha).unsqueeze(-1) * u
    return torch.addcmul(rest, alpha, r).clamp_min(torch.finfo(r.dtype).tiny)


def _softmax_root(
    log_r: Tensor, r: Tensor, beta: Tensor, entropy: Tensor, active: Tensor, allowed: Tensor | None
) -> Tensor:
    r"""$v = \log\alpha$ with $\mathcal H(\alpha r + (1-\alpha)u) = \beta$ where
    ``active`` (else 0), by Newton on $\log(\log k - \mathcal H) = \log(\log k - \beta)$.
    No autograd."""
    n = r.shape[-1]
    u, log_n = _uniform(allowed, n, r)
    tiny = torch.finfo(r.dtype).tiny
    gap = log_n - beta
    log_target = gap.clamp_min(tiny).log()
    divergence = torch.where(active, log_n - entropy, torch.ones_like(entropy))
    # chi^2(r || u) = k sum_i (r_i - 1/k)^2 = mean over the allowed actions of (k r_i - 1)^2
    if allowed is None:
        chi2 = torch.expm1(log_r + log_n).square().mean(-1)
    else:
        ratio = where_allowed(torch.expm1(log_r + log_n.unsqueeze(-1)), allowed, 0.0)
        chi2 = ratio.square().sum(-1) * torch.exp(-log_n)
    chi2 = chi2.clamp_min(tiny)
    lo = torch.maximum((gap / divergence).clamp_min(tiny).log(), 0.5 * (log_target - chi2.log()))
    lo = torch.maximum(lo, log_floor(r.dtype) + torch.as_tensor(log_n, dtype=r.dtype))
    lo = lo.clamp_max(0.0)
    steps = newton_steps("softmax", r.dtype)

    def solve(r: Tensor, log_target: Tensor, lo: Tensor, u: Tensor, log_n: Tensor) -> Tensor:
        r_c = r - u

        def fn(v: Tensor) -> tuple[Tensor, Tensor]:
            p = _mixture(v, r, u)
            log_p = p.log()
            g = (log_n + torch.linalg.vecdot(p, log_p)).clamp_min(tiny)  # log k - H(p)
            # d(log k - H)/d log(alpha) = alpha sum_i (r_i - u_i) log p_i
            return g.log() - log_target, v.exp() * torch.linalg.vecdot(r_c, log_p) / g

        return bracketed_newton(fn, lo, torch.zeros_like(lo), steps)

    u_rows = torch.as_tensor(u, dtype=r.dtype, device=r.device).expand_as(r)
    log_n_rows = torch.as_tensor(log_n, dtype=r.dtype, device=r.device).expand_as(lo)
    return on_rows(active, torch.zeros_like(lo), solve, r, log_target, lo, u_rows, log_n_rows)


def _backward_terms(
    out: Tensor, v: Tensor, log_r: Tensor, beta: Tensor, allowed: Tensor | None
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    r"""The parts of the implicit-function derivatives of `_BoundaryMixture`:
    ``(r, active, alpha, 1/p, r - u, dF/dv, log p)``, each safe on masked entries (where
    r = u = 0)."""
    tiny = torch.finfo(log_r.dtype).tiny
    r = log_r.exp()
    u, _ = _uniform(allowed, r.shape[-1], r)
    active = (-torch.linalg.vecdot(r, where_allowed(log_r, allowed, 0.0)) < beta).unsqueeze(-1)
    alpha = v.exp().unsqueeze(-1)
    out = where_allowed(out, allowed, 0.0)
    inv_p = torch.exp(-out)
    r_c = r - u
    df_dv = -alpha * torch.linalg.vecdot(out + 1.0, r_c).unsqueeze(-1)
    df_dv = torch.where(active & (df_dv < -tiny), df_dv, -torch.ones_like(df_dv))
    return r, active, alpha, inv_p, r_c, df_dv, out


class _BoundaryMixture(PositionalFunction):
    r"""$(z, \beta) \mapsto (\log p, v, \log r)$ with $r = \operatorname{softmax}(z)$,
    $p = \alpha r + (1-\alpha)u$, $v = \log\alpha$, $\mathcal H(p) = \beta$ where
    $\mathcal H(r) < \beta$, else $p = r$, $v = 0$; u uniform on the allowed actions.

    Backward (implicit function theorem), with $y = \log p$ and
    $F = -\sum_i p_i y_i - \beta$:
    $\partial y_i/\partial\log r_j = \delta_{ij}\,\alpha r_i/p_i$,
    $\partial y_i/\partial v = \alpha(r_i - u_i)/p_i$,
    $\partial F/\partial\log r_j = -(y_j + 1)\alpha r_j$,
    $\partial F/\partial v = -\alpha\sum_i (y_i + 1)(r_i - u_i)$,
    $\partial F/\partial\beta = -1$ and $dv = -(\partial F/\partial v)^{-1}dF$; then
    the ``log_softmax`` backward. It uses only the saved inputs and outputs, with differentiable
    ops, so double backward through it is exact.
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(
        logits: Tensor, beta: Tensor, allowed: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor]:
        log_r, r, entropy = _entropy_terms(logits, allowed)
        active = entropy < beta
        v = _softmax_root(log_r, r, beta, entropy, active, allowed)
        u, _ = _uniform(allowed, r.shape[-1], r)
        mixed = where_allowed(_mixture(v, r, u).log(), allowed, -math.inf)
        out = torch.where(active.unsqueeze(-1), mixed, log_r)
        return out, v, log_r

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        logits, beta, allowed = inputs
        out, v, log_r = output
        ctx.mark_non_differentiable(log_r)
        ctx.save_for_backward(logits, beta, out, v, log_r, allowed)

    @staticmethod
    def backward(ctx, g_out: Tensor, g_v: Tensor, _g_log_r: Tensor):
        logits, beta, out, v, log_r, allowed = ctx.saved_tensors
        if torch.is_grad_enabled():  # double backward: log r as a function of the logits
            log_r = torch.log_softmax(logits, dim=-1)
        r, active, alpha, inv_p, r_c, df_dv, out = _backward_terms(out, v, log_r, beta, allowed)
        alpha_r = alpha * r
        s = torch.linalg.vecdot(g_out, alpha * r_c * inv_p).unsqueeze(-1) + g_v.unsqueeze(-1)
        coef = torch.where(active, s / df_dv, torch.zeros_like(s))
        g_log_r = torch.where(active, g_out * alpha_r * inv_p, g_out)
        g_log_r = g_log_r + coef * (out + 1.0) * alpha_r
        g_logits = g_log_r - r * g_log_r.sum(-1, keepdim=True)
        return g_logits, coef.squeeze(-1), None


class _BoundaryMixtureForwardMode(_BoundaryMixture):
    """`_BoundaryMixture` with forward-mode derivatives (``torch.func.jacfwd``,
    ``hessian``); ``torch.compile`` cannot trace a custom ``jvp``, so it uses the base class."""

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        _BoundaryMixture.setup_context(ctx, inputs, output)
        logits, beta, allowed = inputs
        out, v, log_r = output
        ctx.save_for_forward(logits, beta, out, v, log_r, allowed)

    @staticmethod
    def jvp(ctx, t_logits: Tensor, t_beta: Tensor | None, _t_allowed: None):
        """Forward mode (``torch.func.jacfwd``, ``hessian``): the same derivatives."""
        _, beta, out, v, log_r, allowed = ctx.saved_tensors
        r, active, alpha, inv_p, r_c, df_dv, out = _backward_terms(out, v, log_r, beta, allowed)
        t_logits = where_allowed(t_logits, allowed, 0.0)
        t_log_r = t_logits - torch.linalg.vecdot(r, t_logits).unsqueeze(-1)
        d_f = -torch.linalg.vecdot((out + 1.0) * alpha * r, t_log_r).unsqueeze(-1)
        if t_beta is not None:
            d_f = d_f - t_beta.unsqueeze(-1)
        t_v = torch.where(active, -d_f / df_dv, torch.zeros_like(d_f))
        t_out = torch.where(active, alpha * inv_p * (r * t_log_r + r_c * t_v), t_log_r)
        return where_allowed(t_out, allowed, 0.0), t_v.squeeze(-1), None


def _boundary_mixture(
    logits: Tensor, beta: Tensor, sizes: tuple[int, ...], allowed: Tensor | None
) -> tuple[Tensor, Tensor]:
    """The exact projection: `_BoundaryMixture` on broadcast logits and bound, with the mixture
    weight per row."""
    n = logits.shape[-1]
    batch = torch.broadcast_shapes(logits.shape[:-1], beta.shape)
    if allowed is not None:
        allowed = allowed.expand(*batch, n)
    node = _BoundaryMixture if torch.compiler.is_compiling() else _BoundaryMixtureForwardMode
    out, v, _ = node.apply(logits.expand(*batch, n), beta.expand(batch), allowed)
    return out, v.exp()


@dataclass(frozen=True)
class SoftmaxMethod:
    """One soft-max projection and the rules that say where it applies.

    Attributes:
        project: ``fn(logits, beta, sizes, allowed) -> (log_probs, weight)`` on logits that are
            ``-inf`` exactly where ``allowed`` is False (``None``: nothing masked), a tensor
            bound and the factors' sizes; ``weight`` ``[...]`` says how far each row moved
            (1 where the bound holds).
        weight: the name of that weight in a policy's diagnostics.
        exact: the variant that lands on the bound (``exact=True``), if the method has one.
        products: whether it is defined for products of categoricals (``sizes`` with several
            factors, Bernoulli factors).
    """

    project: Projection
    weight: str
    exact: Projection | None = None
    products: bool = False


METHODS: dict[str, SoftmaxMethod] = {
    "tempered": SoftmaxMethod(tempered_projection, "inverse_temperature", products=True),
    "mixture": SoftmaxMethod(_closed_form, "mixture_weight", exact=_boundary_mixture),
}
"""The soft-max projections by name: the tempered soft-max (the KL projection onto the bound,
`projection_layers.tempered`) and the paper's mixture with the uniform distribution (Sec. 6),
whose ``exact`` variant lands on the bound. A new method is one entry here."""

DEFAULT_METHOD = "tempered"
"""The soft-max projection of every layer, functional form and policy unless ``method`` says
otherwise: on the bound, invariant to the logits' scale, defined for products."""


def softmax_method(method: str, exact: bool = False, factors: int = 1) -> SoftmaxMethod:
    """The entry of `METHODS` for ``method``, after checking that it applies.

    Args:
        method: a key of `METHODS`.
        exact: whether its boundary variant is asked for.
        factors: how many independent categoricals the distribution has (a product for > 1).

    Raises:
        ValueError: for an unknown method, ``exact=True`` with a method without an exact
            variant, or a product with a method not defined for products.
    """
    spec = METHODS.get(method) if isinstance(method, str) else None
    if spec is None:
        raise ValueError(f"method must be one of {list(METHODS)}, got {method!r}")
    if factors > 1 and not spec.products:
        raise ValueError(
            f"sizes with several factors need a method defined for products (one of "
            f"{[k for k, v in METHODS.items() if v.products]}): method={method!r} is only "
            "defined for a single categorical, since the mixture of a product of categoricals "
            "with the uniform distribution is not a product"
        )
    if exact and spec.exact is None:
        raise ValueError(
            f"exact=True applies to the methods with an exact variant "
            f"({[k for k, v in METHODS.items() if v.exact is not None]}); method={method!r} "
            "already lands on the bound"
        )
    return spec


def softmax_projection_fn(method: str, exact: bool, sizes: tuple[int, ...]) -> Projection:
    """The checked projection function of `METHODS` for these options."""
    spec = softmax_method(method, exact, len(sizes))
    return spec.exact if exact else spec.project


def softmax_entropy_projection(
    logits: Tensor,
    min_entropy: float | Tensor,
    exact: bool = False,
    method: str = DEFAULT_METHOD,
    sizes: Sequence[int] | None = None,
) -> Tensor:
    r"""Log-probabilities of a distribution with entropy $\ge$ ``min_entropy``, equal to
    ``log_softmax(logits)`` where the bound holds. A masked action (logit ``-inf``) keeps
    probability 0, and the bound holds over the allowed actions.

    Args:
        logits: unnormalised logits ``[..., n]`` (normalised log-probabilities give the same);
            with ``sizes``, the logits of several factors side by side; ``-inf`` masks an action.
        min_entropy: $\beta \le \log k$, k the allowed actions of a row (of each factor, summed
            over the factors with ``sizes``); a float or a tensor broadcasting with
            ``logits[..., 0]`` (one bound per state).
        exact: ``method="mixture"`` only: the mixture weight solves $\mathcal H = \beta$, so
            that the result lies on the bound where it is active; else the closed form of Sec. 6
            (inside).
        method: a key of `METHODS`: ``"tempered"`` (the default, $\operatorname{softmax}(s z)$,
            the KL projection onto the bound: on the bound, invariant to the logits' scale) or
            ``"mixture"`` (Sec. 6, the paper's, with the uniform distribution on the allowed
            actions).
        sizes: the category counts of independent factors (a ``MultiDiscrete`` action; methods
            defined for products only); the bound is on their total entropy.

    Returns:
        Log-probabilities ``[..., n]`` (per factor with ``sizes``), ``-inf`` on masked actions.

    Raises:
        ValueError: for ``min_entropy`` not finite or above $\log k$, no category dimension, an
            unknown method or an option it does not have, or no allowed action in a row.
    """
    if logits.dim() < 1:
        raise ValueError(f"logits must have shape [..., n] with n >= 1, got {tuple(logits.shape)}")
    sizes = check_sizes(sizes, logits.shape[-1])
    return project(softmax_projection_fn(method, exact, sizes), logits, min_entropy, sizes)[0]


def softmax_projected(
    fn: Projection, logits: Tensor, min_entropy: float, sizes: tuple[int, ...]
) -> tuple[Tensor, Tensor]:
    """``(logits, 1)`` where the bound holds in every row (the same tensor), else
    ``project(fn, ...)``: log-probabilities and the weight of the method per row."""

    def lowest(x: Tensor) -> float:
        return softmax_min_entropy(x, sizes)

    return unless_bound_holds(
        logits, min_entropy, sizes, lowest, lambda x, b: project(fn, x, b, sizes)
    )


def softmax_projected_logits(
    logits: Tensor,
    min_entropy: float,
    exact: bool = False,
    method: str = DEFAULT_METHOD,
    sizes: Sequence[int] | None = None,
) -> Tensor:
    r"""Logits of the projection of ``softmax(logits)``: ``logits`` itself (the same tensor) if
    $\mathcal H \ge \beta$ in every row, where every projection is the identity, else
    `softmax_entropy_projection()` (its log-probabilities).

    The form a policy needs once per environment step: one cheap test of the bound
    (`softmax_min_entropy()`) and the projection only where it binds somewhere. Values and
    first and second derivatives equal those of the projection, which selects the unprojected
    branch where the bound holds. Not for ``torch.compile`` (the test reads the data).

    Args:
        logits: unnormalised logits ``[..., n]``.
        min_entropy: $\beta$, one float for every row.
        exact: see `softmax_entropy_projection()`.
        method: see `softmax_entropy_projection()`.
        sizes: see `softmax_entropy_projection()`.

    Raises:
        ValueError: as `softmax_entropy_projection()`.
        TypeError: if ``min_entropy`` is a tensor.
    """
    sizes = check_sizes(sizes, logits.shape[-1])
    fn = softmax_projection_fn(method, exact, sizes)
    return softmax_projected(fn, logits, min_entropy, sizes)[0]


def softmax_entropy_feasible(
    log_probs: Tensor,
    min_entropy: float | Tensor,
    atol: float | None = None,
    sizes: Sequence[int] | None = None,
) -> Tensor:
    r"""Whether $\mathcal H(\operatorname{softmax}(z)) \ge \beta$ holds up to rounding, per
    row of ``log_probs`` (or logits) ``[..., n]``; ``atol`` defaults to
    `rounding_slack()`. Returns a bool tensor ``[...]``."""
    entropy = softmax_entropy(log_probs, sizes)
    bound = as_bound(min_entropy, entropy)
    return entropy >= bound - rounding_slack(entropy, bound, atol)
