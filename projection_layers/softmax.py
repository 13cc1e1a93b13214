r"""Entropy projection of soft-max distributions (Sec. 6).

For logits :math:`z \in \mathbb R^n` with probabilities :math:`r = \operatorname{softmax}(z)` and a
bound :math:`\beta \le \log n`,

.. math::
    g_\beta(z) = \begin{cases} r & \mathcal H(r) \ge \beta \\
    \alpha r + (1-\alpha)\,u, \quad \alpha = \frac{\log n - \beta}{\log n - \mathcal H(r)} &
    \text{otherwise}\end{cases}

with u uniform. Since the entropy of a mixture is at least the mixture of the entropies,
:math:`\mathcal H(g_\beta(z)) \ge \alpha\mathcal H(r) + (1-\alpha)\log n = \beta`; the inequality
is strict unless r = u, so where the bound is active the result lies strictly inside it.

Everything runs in log space: :math:`\log r` from ``log_softmax`` and the mixture from
``logaddexp(log α + log r, log(1-α) - log n)``, so logits of :math:`\pm 10^4` give finite values and
gradients. The mixture weight is one closed-form scalar per distribution: no iteration.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._fast import mixture_alpha_cap, softmax_projection_fast
from ._kernels import kernels_for
from ._ops import logaddexp
from .exact import boundary_mix_with_uniform
from .validation import _can_inspect, as_bound, is_plain_eager


def softmax_entropy(logits: Tensor) -> Tensor:
    r"""Entropy :math:`-\sum_i r_i\log r_i` of ``softmax(logits)``, ``[...]``, in log space."""
    log_p = torch.log_softmax(logits, dim=-1)
    return -(log_p.exp() * log_p).sum(-1)


def softmax_min_entropy(logits: Tensor) -> float:
    r""":math:`\min_s \mathcal H(\operatorname{softmax}(z_s))` over the rows of ``logits [..., n]``,
    as a float, without gradient: one fused kernel call on CPU (a cheap test of whether a bound
    binds anywhere in a batch), else eager ops."""
    kernels = kernels_for(logits)
    if kernels is not None:  # the kernel only reads the data: no graph is recorded
        flat = logits if logits.dim() == 2 else logits.reshape(-1, logits.shape[-1])
        return kernels.softmax_min_entropy(flat.contiguous())
    flat = logits.detach().reshape(-1, logits.shape[-1])
    return float(softmax_entropy(flat).min()) if flat.shape[0] else math.inf


def softmax_projected_logits(logits: Tensor, min_entropy: float) -> Tensor:
    r"""Logits of the Sec. 6 projection of ``softmax(logits)``: ``logits`` itself (the same
    tensor) if :math:`\mathcal H \ge \beta` in every row, where the projection is the identity,
    else :func:`softmax_entropy_projection` (its log-probabilities).

    The form a policy needs once per environment step: on CPU without a graph to record it is
    one fused kernel call, which allocates nothing where the bound holds. With a graph it tests
    the bound (:func:`softmax_min_entropy`) and projects only if it binds somewhere; values and
    first and second derivatives equal those of the projection, which selects the unprojected
    branch where the bound holds.

    Args:
        logits: unnormalised logits ``[..., n]``.
        min_entropy: :math:`\beta \le \log n`, one float for every row.

    Raises:
        ValueError: if ``min_entropy > log n``.
    """
    if isinstance(min_entropy, Tensor):
        raise TypeError("min_entropy must be a float here; use softmax_entropy_projection")
    beta = float(min_entropy)
    _check_min_entropy(beta, logits.shape[-1])
    if logits.dim() == 2 and not (logits.requires_grad and torch.is_grad_enabled()):
        kernels = kernels_for(logits)
        if kernels is not None:
            return kernels.softmax_projected_logits(
                logits.contiguous(), beta, mixture_alpha_cap(logits.dtype)
            )
    if softmax_min_entropy(logits) >= beta:
        return logits
    return softmax_entropy_projection(logits, beta)


def _check_min_entropy(min_entropy: float | Tensor, n: int) -> None:
    log_n = math.log(n)
    if isinstance(min_entropy, Tensor):
        if _can_inspect(min_entropy) and not bool((min_entropy <= log_n + 1e-12).all()):
            raise ValueError(
                f"min_entropy must be <= log(n) = {log_n:.6g} for n = {n} actions "
                f"(allowed range (-inf, log n]), got max {float(min_entropy.max())}"
            )
    elif not min_entropy <= log_n + 1e-12:
        raise ValueError(
            f"min_entropy must be <= log(n) = {log_n:.6g} for n = {n} actions "
            f"(allowed range (-inf, log n]), got {min_entropy}"
        )


def softmax_mixture_weight(
    log_p: Tensor, min_entropy: float | Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    r"""Closed-form :math:`\alpha` of Sec. 6 and where it applies.

    Args:
        log_p: normalised log-probabilities ``[..., n]``.
        min_entropy: :math:`\beta`.

    Returns:
        ``(alpha, active, entropy)``, each ``[...]``: alpha is 1 where the bound already holds.
    """
    n = log_p.shape[-1]
    log_n = math.log(n)
    beta = as_bound(min_entropy, log_p)
    entropy = -(log_p.exp() * log_p).sum(-1)
    active = entropy < beta
    denom = torch.where(active, log_n - entropy, torch.ones_like(entropy))
    alpha = torch.where(active, (log_n - beta) / denom, torch.ones_like(entropy))
    alpha = torch.where(active, alpha.clamp(0.0, mixture_alpha_cap(log_p.dtype)), alpha)
    return alpha, active, entropy


def mix_with_uniform(log_p: Tensor, alpha: Tensor, active: Tensor) -> Tensor:
    r""":math:`\log(\alpha r + (1-\alpha)/n)` where ``active``, else ``log_p`` (safe operands)."""
    n = log_p.shape[-1]
    tiny = torch.finfo(log_p.dtype).tiny
    alpha_s = torch.where(active, alpha, torch.full_like(alpha, 0.5)).unsqueeze(-1)
    log_alpha = alpha_s.clamp_min(tiny).log()
    log_rest = (1.0 - alpha_s).clamp_min(tiny).log() - math.log(n)
    mixed = logaddexp(log_alpha + log_p, log_rest)
    return torch.where(active.unsqueeze(-1), mixed, log_p)


def softmax_entropy_projection(
    logits: Tensor, min_entropy: float | Tensor, exact: bool = False
) -> Tensor:
    r"""Sec. 6: log-probabilities of a distribution with entropy :math:`\ge` ``min_entropy``.

    Args:
        logits: unnormalised logits ``[..., n]``.
        min_entropy: :math:`\beta \le \log n`; a float or a tensor broadcasting with
            ``logits[..., 0]`` (one bound per state).
        exact: if True, the mixture weight solves :math:`\mathcal H = \beta` (a few safeguarded
            Newton steps) so that the result lies on the bound where it is active (see
            :mod:`projection_layers.exact`); else the closed form of Sec. 6.

    Returns:
        Log-probabilities ``[..., n]``; equal to ``log_softmax(logits)`` where the bound holds.

    Raises:
        ValueError: if ``min_entropy > log n`` or ``logits`` has no action dimension.
    """
    if logits.dim() < 1 or logits.shape[-1] < 1:
        raise ValueError(f"logits must have shape [..., n] with n >= 1, got {tuple(logits.shape)}")
    _check_min_entropy(min_entropy, logits.shape[-1])
    if exact:
        return boundary_mix_with_uniform(logits, min_entropy)
    if is_plain_eager(logits):
        return softmax_projection_fast(logits, min_entropy, _reference)
    return _reference(logits, min_entropy)


def _reference(logits: Tensor, min_entropy: float | Tensor) -> Tensor:
    """The projection as a plain autograd graph (used under transforms and for 2nd derivatives)."""
    log_p = torch.log_softmax(logits, dim=-1)
    alpha, active, _ = softmax_mixture_weight(log_p, min_entropy)
    return mix_with_uniform(log_p, alpha, active)
