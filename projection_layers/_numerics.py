"""Numerically safe building blocks shared by the projections: a log-sum of two exponentials
with finite second derivatives, and the one root finder that every exact variant and the dual
solves of the direct search (``rl.search``'s REPS and MORE) use."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from .validation import is_plain_eager

NEWTON_STEPS: dict[str, dict[torch.dtype, int]] = {
    "softmax": {torch.float64: 5, torch.float32: 3},
    "gaussian": {torch.float64: 5, torch.float32: 4},
}
"""Safeguarded Newton steps per root, by solver and dtype (other dtypes: the float32 count).

Chosen from sweeps over random and extreme inputs: with these counts the float64 results are on
the boundary to ~1e-14 (soft-max entropy) and ~1e-12 relative (Gaussian KL), the float32 results
to their rounding level; one step fewer costs several digits in float64."""


def newton_steps(kind: str, dtype: torch.dtype) -> int:
    """The step count of `NEWTON_STEPS` for a solver (``"softmax"``, ``"gaussian"``)."""
    table = NEWTON_STEPS[kind]
    return table.get(dtype, table[torch.float32])


def log_floor(dtype: torch.dtype) -> float:
    """Smallest log-weight used, ``log(tiny) + 1``: the weight stays a normal number."""
    return math.log(torch.finfo(dtype).tiny) + 1.0


class PositionalFunction(torch.autograd.Function):
    """A ``torch.autograd.Function`` (``setup_context`` style, so that it runs under
    ``torch.func`` transforms) called with every argument of ``forward`` positional.

    ``Function.apply`` binds the arguments to ``forward``'s signature with ``inspect`` on every
    call, which is a no-op then and cost about 45 us (under cProfile) of the 0.4 ms of a
    two-category tempered projection of one state. Outside transforms this ``apply`` goes
    straight to the C++ one, as torch's does after the binding; under transforms it is torch's.
    """

    @classmethod
    def apply(cls, *args):  # type: ignore[override]
        if torch._C._are_functorch_transforms_active():
            return super().apply(*args)
        args = torch._functorch.utils.unwrap_dead_wrappers(args)
        return super(torch.autograd.Function, cls).apply(*args)  # the C++ apply


def logaddexp(a: Tensor, b: Tensor) -> Tensor:
    r"""$\log(e^a + e^b)$ with finite first *and second* derivatives for any finite inputs.

    ``torch.logaddexp``'s double backward overflows when $|a - b|$ is large (logits of
    $\pm 10^4$) and returns NaN. Here the shift $m = \max(a, b)$ is detached: the value
    does not depend on m, so its derivatives are exact and only ever exponentiate non-positive
    numbers.
    """
    m = torch.maximum(a, b).detach()
    return m + torch.log(torch.exp(a - m) + torch.exp(b - m))


def bracketed_newton(
    fn: Callable[[Tensor], tuple[Tensor, Tensor]],
    lo: Tensor,
    hi: Tensor,
    steps: int,
    feasible_end: bool = False,
    tol: float | Tensor | None = None,
    start: Tensor | None = None,
) -> Tensor | tuple[Tensor, Tensor, Tensor]:
    r"""Root of an increasing ``F`` in ``[lo, hi]`` (``F(lo) <= 0 <= F(hi)``), elementwise.

    ``fn(v) -> (F(v), F'(v))``. Starting at ``start`` (default ``lo``; any point of the
    bracket), each step evaluates F, shrinks the bracket
    with the sign of F, and takes the Newton step, or the bisection step if the Newton step is
    not finite or leaves the bracket. A NaN value of F counts as positive (too far right). A
    fixed number of steps and no data-dependent Python branch, so it runs under
    ``torch.func.vmap`` and ``torch.compile(fullgraph=True)``; with ``tol``, in plain eager mode
    only, it stops early once $|F| \le$ ``tol`` everywhere (one host synchronisation per step,
    for solves whose step count varies widely with the input); a tensor ``tol`` (``lo``'s shape)
    sets it per element, ``inf`` where an element must not hold the others back.

    Returns:
        The last point; with ``feasible_end``, ``(last point, left end of the final bracket (the
        largest point seen with F <= 0), converged)``, where ``converged`` says where the early
        stop found $|F| \le$ ``tol`` at the last point (all False without an early stop).
    """
    v = lo if start is None else start
    early = tol is not None and is_plain_eager(lo)
    converged = torch.zeros_like(lo, dtype=torch.bool)
    for _ in range(steps):
        val, slope = fn(v)
        if early:
            done = val.abs() <= tol
            if bool(done.all()):
                converged = done
                break
        # comparisons with NaN are False: a NaN value counts as right of the root, and a NaN
        # Newton step is replaced by bisection
        left = val <= 0
        lo = torch.where(left, v, lo)
        hi = torch.where(left, hi, v)
        newton = v - val / slope
        # inside the bracket: clamping changes nothing (a NaN step stays NaN and fails the test)
        ok = torch.clamp(newton, lo, hi) == newton
        v = torch.where(ok, newton, 0.5 * (lo + hi))
    return (v, lo, converged) if feasible_end else v


COMPACT_MIN_ROWS = 512
"""Below this many rows, gathering the masked rows costs more than it saves (measured on CPU)."""


def on_rows(mask: Tensor, fallback: Tensor, fn: Callable[..., Tensor], *rows: Tensor) -> Tensor:
    """``fn(*rows)`` where ``mask``, ``fallback`` elsewhere; each of ``rows`` and the result have
    ``mask``'s shape as leading dimensions.

    In plain eager mode, from `COMPACT_MIN_ROWS` rows on, ``fn`` sees only the masked rows
    (a root solve costs a fixed number of passes, and in most batches the bound binds in a small
    share of the rows); under ``torch.func`` transforms and ``torch.compile``, where
    data-dependent shapes are not allowed, it runs on every row and the result is selected.
    """
    rows = tuple(t.expand(mask.shape + t.shape[mask.dim() :]) for t in rows)
    if mask.numel() < COMPACT_MIN_ROWS or not is_plain_eager(fallback):
        return torch.where(mask, fn(*rows), fallback)
    index = mask.reshape(-1).nonzero().squeeze(-1)
    if index.numel() == 0:
        return fallback
    flat = fallback.reshape(-1).clone()
    flat[index] = fn(*(t.reshape(-1, *t.shape[mask.dim() :])[index] for t in rows))
    return flat.reshape(fallback.shape)
