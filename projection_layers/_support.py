r"""What every soft-max projection shares: the factors of a product, the support of masked logits
(``-inf``, as action masking produces), the check of a bound against the largest entropy that
support allows, the empty batch, and the shortcut that returns the input where the bound holds.

A masked action (logit ``-inf``) keeps probability exactly 0: every projection works on the
allowed actions alone, its bound is checked against $\log N = \sum_g \log k_g$ ($k_g$ the allowed
categories of factor g, per row), and a masked logit gets a zero gradient.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from .validation import _can_inspect, is_plain_eager

Projection = Callable[..., tuple[Tensor, Tensor]]
"""``fn(logits, beta, sizes, allowed) -> (log_probs, weight)``: a soft-max projection on logits
whose masked entries are ``-inf`` (``allowed`` says where they are not, ``None`` when none are),
a bound ``beta`` (tensor) and the factors' sizes, with a per-row weight of how far it moved."""


def check_sizes(sizes: Sequence[int] | None, n: int) -> tuple[int, ...]:
    """The factors' category counts as a tuple (one factor of ``n`` by default)."""
    if sizes is None:
        return (n,)
    sizes = tuple(int(k) for k in sizes)
    if not sizes or any(k < 1 for k in sizes) or sum(sizes) != n:
        raise ValueError(
            f"sizes must be positive category counts summing to the last dimension {n}, got "
            f"{list(sizes)}"
        )
    return sizes


def groups(z: Tensor, sizes: tuple[int, ...]) -> list[Tensor]:
    """``z [..., N]`` as the factors ``[..., n_g]`` (one ``[..., G, n]`` view for equal sizes)."""
    if len(sizes) == 1:
        return [z]
    if len(set(sizes)) == 1:
        return [z.unflatten(-1, (len(sizes), sizes[0]))]
    return list(torch.split(z, list(sizes), dim=-1))


def sum_factors(t: Tensor, batch_dims: int) -> Tensor:
    """A per-factor quantity ``[..., G]`` of an equal-sized product summed to ``[...]``."""
    return t.sum(-1) if t.dim() > batch_dims else t


def allowed_actions(logits: Tensor) -> Tensor | None:
    """Where ``logits`` are not ``-inf``, or ``None`` where nothing is masked.

    ``None`` (the unmasked path) is decided in plain eager mode only; under ``torch.compile`` and
    ``torch.func`` transforms every input takes the masked path, which gives the same result.
    NaN logits count as allowed, so that NaN in gives NaN out.
    """
    masked = torch.isneginf(logits)
    if is_plain_eager(logits) and not bool(masked.any()):
        return None
    return ~masked


def where_allowed(x: Tensor, allowed: Tensor | None, fill: float) -> Tensor:
    """``x`` where allowed, ``fill`` on masked entries (``x`` itself without a mask)."""
    return x if allowed is None else torch.where(allowed, x, fill)


def log_support(allowed: Tensor | None, sizes: tuple[int, ...], like: Tensor) -> float | Tensor:
    r"""$\log N = \sum_g \log k_g$, the largest entropy: a float without a mask, else per row
    ``[...]`` ($-\infty$ where a factor has no allowed category)."""
    if allowed is None:
        return sum(math.log(n) for n in sizes)
    batch_dims = allowed.dim() - 1
    total = None
    for part in groups(allowed, sizes):
        log_k = part.sum(-1).to(like.dtype).log()
        log_k = sum_factors(log_k, batch_dims)
        total = log_k if total is None else total + log_k
    return total


@functools.lru_cache(maxsize=64)
def _largest_entropy(sizes: tuple[int, ...]) -> float:
    return sum(math.log(k) for k in sizes)


def _raise_above(value: float, sizes: tuple[int, ...]) -> None:
    n = math.prod(sizes)
    kind = "categories" if len(sizes) == 1 else "outcomes"
    raise ValueError(
        f"min_entropy must be <= log(n) = {_largest_entropy(sizes):.6g} for n = {n} {kind} and "
        f"finite (allowed range (-inf, log n]), got {value}"
    )


def check_bound(
    min_entropy: float | Tensor, sizes: tuple[int, ...], log_n: float | Tensor | None = None
) -> None:
    r"""Raise ``ValueError`` unless ``min_entropy`` is finite and at most the largest entropy:
    $\log N$ of all outcomes, and, with masked logits (``log_n`` per row), of the allowed ones.
    Tensor values are read only where `set_validate_args()` and the context allow."""
    top = _largest_entropy(sizes)
    if isinstance(min_entropy, Tensor):
        if not _can_inspect(min_entropy) or min_entropy.numel() == 0:
            return
        bad = ~(torch.isfinite(min_entropy) & (min_entropy <= top + 1e-12))
        if bool(bad.any()):
            _raise_above(min_entropy[bad].flatten()[0].item(), sizes)
    elif not (math.isfinite(min_entropy) and min_entropy <= top + 1e-12):
        _raise_above(min_entropy, sizes)
    if isinstance(log_n, Tensor) and _can_inspect(log_n) and log_n.numel():
        beta = torch.as_tensor(min_entropy, dtype=log_n.dtype, device=log_n.device)
        over = (beta > log_n + 1e-12) | torch.isneginf(log_n)
        if bool(over.any()):
            row = int(over.reshape(-1).nonzero()[0])
            limit = log_n.reshape(-1)[row].item()
            if limit == -math.inf:
                raise ValueError(
                    f"every row of the logits needs an allowed action in each factor (one logit "
                    f"above -inf); row {row} has none, so no min_entropy can hold there"
                )
            value = beta.expand(log_n.shape).reshape(-1)[row].item()
            raise ValueError(
                f"min_entropy must be <= log(k) = {limit:.6g}, the log of the number of allowed "
                f"(not masked) outcomes k = {math.exp(limit):.6g} of row {row} (allowed range "
                f"(-inf, log k]), got {value}"
            )


def project(
    fn: Projection, logits: Tensor, min_entropy: float | Tensor, sizes: tuple[int, ...]
) -> tuple[Tensor, Tensor]:
    """``fn`` on ``logits``, after the checks every soft-max projection shares: a category
    dimension, the bound against the allowed outcomes, and the empty batch (empty results).
    Masked logits are cut off from the graph, so their gradient is 0."""
    if logits.dim() < 1 or logits.shape[-1] < 1:
        raise ValueError(f"logits must have shape [..., n] with n >= 1, got {tuple(logits.shape)}")
    check_bound(min_entropy, sizes)
    beta = torch.as_tensor(min_entropy, dtype=logits.dtype, device=logits.device)
    if logits.numel() == 0:
        batch = torch.broadcast_shapes(logits.shape[:-1], beta.shape)
        empty = logits.expand(*batch, logits.shape[-1])
        return empty * 1.0, empty.new_ones(batch)
    allowed = allowed_actions(logits)
    if allowed is not None:
        check_bound(min_entropy, sizes, log_support(allowed, sizes, logits))
        logits = torch.where(allowed, logits, -math.inf)
    return fn(logits, beta, sizes, allowed)


def unless_bound_holds(
    logits: Tensor,
    min_entropy: float,
    sizes: tuple[int, ...],
    lowest_entropy: Callable[[Tensor], float],
    fn: Callable[[Tensor, float], tuple[Tensor, Tensor]],
) -> tuple[Tensor, Tensor]:
    r"""``(logits, 1)`` -- the input itself and a unit weight per row -- where the bound holds in
    every row, else ``fn(logits, min_entropy)``.

    The form a policy needs once per environment step: one cheap test of the bound without a
    graph (``lowest_entropy``, the smallest entropy over the rows), and the projection only
    where it binds somewhere. Every projection is the identity where the bound holds, so values
    and first and second derivatives are the projection's. Not for ``torch.compile`` (the test
    reads the data).

    Raises:
        TypeError: if ``min_entropy`` is a tensor.
        ValueError: for a bound that is not finite or above the largest entropy.
    """
    if isinstance(min_entropy, Tensor):
        raise TypeError("min_entropy must be a float here; call the projection itself")
    beta = float(min_entropy)
    check_bound(beta, sizes)
    # every distribution on a finite set has entropy >= 0: a bound <= 0 holds everywhere
    if logits.numel() == 0 or beta <= 0.0 or lowest_entropy(logits) >= beta:
        return logits, logits.new_ones(logits.shape[:-1])
    return fn(logits, beta)
