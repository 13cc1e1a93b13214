"""Argument checks shared by the functional projections, public for code that builds on them
(a caller that checks q once per iteration and then calls the layers' steps, as `rl` does).

Shape checks always run. Value checks on tensors (a positive Cholesky diagonal, a bound given as a
tensor) need to read the data, so they are skipped inside ``torch.func`` transforms (``vmap``,
``grad``), while compiling, and when disabled with `set_validate_args()` (as
``torch.distributions`` does), e.g. to avoid a device synchronisation per call on a GPU.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

try:
    from torch._C._functorch import is_functorch_wrapped_tensor as _is_transformed
except ImportError:  # pragma: no cover - older torch

    def _is_transformed(t: Tensor) -> bool:
        return False


__all__ = [
    "set_validate_args",
    "validate_args_enabled",
    "is_plain_eager",
    "check_positive",
    "check_eps_beta",
    "check_cholesky_diagonal",
    "condition_limit",
    "resolution",
    "check_scale_tril",
    "log_std_range",
    "check_log_std",
    "check_finite_bound",
    "check_last_dim",
    "covariance_kind",
    "as_bound",
    "check_min_entropy",
    "rounding_slack",
]

_VALIDATE = True


def set_validate_args(value: bool) -> None:
    """Turn the data-dependent argument checks on (default) or off, globally."""
    global _VALIDATE
    _VALIDATE = bool(value)


def validate_args_enabled() -> bool:
    """Whether data-dependent argument checks are on."""
    return _VALIDATE


def _can_inspect(t: Tensor) -> bool:
    if not _VALIDATE or torch.compiler.is_compiling():
        return False
    return not _is_transformed(t)


def is_plain_eager(t: Tensor) -> bool:
    """True outside ``torch.func`` transforms and ``torch.compile`` (where data-dependent shapes
    and host synchronisations are allowed)."""
    return not (torch.compiler.is_compiling() or _is_transformed(t))


def check_positive(name: str, value: float | Tensor) -> None:
    """Raise ``ValueError`` unless ``value > 0`` (every element for a tensor)."""
    if isinstance(value, Tensor):
        if _can_inspect(value) and not bool((value > 0).all()):
            raise ValueError(f"{name} must be > 0 (allowed range (0, inf)), got {value}")
    elif not value > 0:
        raise ValueError(f"{name} must be > 0 (allowed range (0, inf)), got {value}")


def check_eps_beta(eps: float | Tensor, beta: float | Tensor) -> None:
    """Check ``eps > 0`` and ``0 <= beta < eps`` (the combined projection of Sec. 3)."""
    check_positive("eps", eps)
    if isinstance(beta, Tensor) or isinstance(eps, Tensor):
        b = torch.as_tensor(beta)
        e = torch.as_tensor(eps)
        if _can_inspect(b) and _can_inspect(e):
            if not bool((b >= 0).all()):
                raise ValueError(f"beta must be >= 0 (allowed range [0, eps)), got {beta}")
            if not bool((b < e).all()):
                raise ValueError(
                    f"beta must be < eps (allowed range [0, eps)), got beta={beta}, eps={eps}"
                )
        return
    if not beta >= 0:
        raise ValueError(f"beta must be >= 0 (allowed range [0, eps)), got {beta}")
    if not beta < eps:
        raise ValueError(f"beta must be < eps (allowed range [0, eps)), got beta={beta}, eps={eps}")


def _first_bad(t: Tensor, ok: Tensor) -> list[float]:
    return t[~ok].flatten()[:3].tolist()


def check_cholesky_diagonal(name: str, diag: Tensor) -> None:
    """Raise ``ValueError`` if a Cholesky diagonal (or a std) is not positive and finite."""
    if not _can_inspect(diag) or diag.numel() == 0:
        return
    # one reduction pass; a NaN makes both extremes NaN, which fails both comparisons
    lo, hi = torch.aminmax(diag.detach())
    if lo.item() > 0 and hi.item() < math.inf:
        return
    raise ValueError(
        f"{name} must have a positive, finite diagonal (allowed range (0, inf)); "
        f"found entries such as {_first_bad(diag, (diag > 0) & torch.isfinite(diag))}"
    )


def condition_limit(dtype: torch.dtype) -> float:
    r"""The largest condition number `resolution()` the full-covariance KL layers accept:
    $1/\sqrt{u}$ of the dtype (2.9e3 in float32, 6.7e7 in float64). A solve with $A_q$ is off
    by about that many ulps, so beyond it a KL is not resolved to the $\sqrt u$ slack of
    `rounding_slack()`."""
    return 1.0 / math.sqrt(torch.finfo(dtype).eps)


def resolution(tril: Tensor, mean: Tensor | None = None) -> tuple[Tensor, Tensor]:
    r"""How many ulps a solve with lower-triangular ``tril`` $= A$ ``[..., d, d]`` can lose.

    Returns:
        ``(kappa, rho)``, each ``[...]``: Skeel's condition number
        $\kappa = \|\,|A^{-1}|\,|A|\,\|_\infty$ (1 for a diagonal A, and unchanged by
        scaling A's rows, which costs no accuracy), and
        $\rho = \|\,|A^{-1}|\,|\mu|\,\|_\infty$ for ``mean`` $= \mu$ ``[..., d]``
        (zeros without it): an ulp of every coordinate of $\mu$ moves $A^{-1}\mu$ by up to
        $\rho$ ulps.
    """
    eye = torch.eye(tril.shape[-1], dtype=tril.dtype, device=tril.device).expand_as(tril)
    inv = torch.linalg.solve_triangular(tril, eye, upper=False).abs()
    kappa = (inv @ tril.abs()).sum(-1).amax(-1)
    if mean is None:
        return kappa, torch.zeros_like(kappa)
    return kappa, (inv @ mean.abs().unsqueeze(-1)).squeeze(-1).amax(-1)


def check_scale_tril(
    name: str, tril: Tensor, mean: Tensor | None = None, conditioning: bool = True
) -> None:
    r"""Raise ``ValueError`` unless ``tril [..., d, d]`` is lower-triangular with a positive, finite
    diagonal and, with ``conditioning``, both numbers of `resolution()` (with q's ``mean``) are at
    most `condition_limit()` of the dtype.

    One host synchronisation per call; skipped where `check_positive()` skips."""
    if not _can_inspect(tril) or tril.numel() == 0:
        return
    t = tril.detach()
    diag = torch.diagonal(t, dim1=-2, dim2=-1)
    lo, hi = torch.aminmax(diag)
    stats = [lo, hi, torch.triu(t, 1).abs().amax()]
    if conditioning:
        kappa, rho = resolution(t, None if mean is None else mean.detach().to(t.dtype))
        stats += [kappa.amax(), rho.amax()]
    stats = torch.stack(stats).tolist()
    if not (stats[0] > 0 and stats[1] < math.inf):
        check_cholesky_diagonal(name, diag)
    if not stats[2] == 0:
        raise ValueError(
            f"{name} must be lower-triangular (a Cholesky factor, zeros above the diagonal); "
            f"found entries up to {stats[2]:.3g} in magnitude above it"
        )
    if not conditioning:
        return
    limit = condition_limit(t.dtype)
    hint = " (use float64)" if t.dtype != torch.float64 else ""
    if not stats[3] <= limit:
        raise ValueError(
            f"{name} is too ill-conditioned for {t.dtype}: its condition number "
            f"|| |A_q^-1| |A_q| ||_inf = {stats[3]:.3g} exceeds {limit:.3g} (1/sqrt of the dtype's "
            f"eps; allowed range [1, {limit:.3g}]), beyond which a KL is not resolved{hint}"
        )
    if not stats[4] <= limit:
        raise ValueError(
            f"q_mean is too far from 0 relative to {name} for {t.dtype}: "
            f"|| |A_q^-1| |q_mean| ||_inf = {stats[4]:.3g} exceeds {limit:.3g} (allowed range "
            f"[0, {limit:.3g}]): one ulp of q_mean is more than sqrt(eps) of q's std, so the "
            f"projected mean cannot be placed within the bound{hint}"
        )


def log_std_range(dtype: torch.dtype) -> tuple[float, float]:
    """``(log tiny, log max)`` of a floating dtype: log-stds whose ``exp`` is a positive, normal,
    finite number."""
    info = torch.finfo(dtype)
    return math.log(info.tiny), math.log(info.max)


def check_log_std(name: str, log_std: Tensor) -> None:
    """Raise ``ValueError`` if a projected log-std (or log Cholesky diagonal) lies outside
    `log_std_range()`, where ``exp`` under- or overflows. NaN passes (NaN in, NaN out)."""
    if not _can_inspect(log_std) or log_std.numel() == 0:
        return
    lo, hi = torch.aminmax(log_std.detach())
    low, high = log_std_range(log_std.dtype)
    lo_v, hi_v = torch.stack([lo, hi]).tolist()
    if lo_v < low or hi_v > high:
        raise ValueError(
            f"{name} gives log-stds (or log Cholesky diagonals) in [{lo_v:.4g}, {hi_v:.4g}] "
            "after the projection; "
            f"{log_std.dtype} represents a positive finite std only for log-stds in "
            f"[{low:.4g}, {high:.4g}] (use float64 or rescale)"
        )


def check_finite_bound(name: str, value: float | Tensor) -> None:
    """Raise ``ValueError`` if a bound is NaN or infinite."""
    if isinstance(value, Tensor):
        if _can_inspect(value) and not bool(torch.isfinite(value).all()):
            raise ValueError(f"{name} must be finite (allowed range (-inf, inf)), got {value}")
    elif not math.isfinite(value):
        raise ValueError(f"{name} must be finite (allowed range (-inf, inf)), got {value}")


def check_last_dim(name: str, t: Tensor, d: int, trailing: int = 1) -> None:
    """Check that the last ``trailing`` dimensions of ``t`` all have size ``d``."""
    if t.dim() < trailing or tuple(t.shape[-trailing:]) != (d,) * trailing:
        want = "[..., " + ", ".join(["d"] * trailing) + "]"
        raise ValueError(f"{name} must have shape {want} with d={d}, got {tuple(t.shape)}")


def covariance_kind(q_mean: Tensor, q_scale_tril: Tensor) -> bool:
    """Return True for a diagonal Gaussian, False for a full covariance.

    The rule is by rank: ``q_scale_tril`` with the rank of ``q_mean`` (``[..., d]``) is a std,
    one rank more (``[..., d, d]``) is a lower Cholesky factor. Batch dimensions broadcast.

    Raises:
        ValueError: if the shapes fit neither form.
    """
    if q_mean.dim() < 1:
        raise ValueError(f"q_mean must have shape [..., d], got {tuple(q_mean.shape)}")
    d = q_mean.shape[-1]
    if q_scale_tril.dim() == q_mean.dim() and q_scale_tril.shape[-1] == d:
        return True
    if q_scale_tril.dim() == q_mean.dim() + 1 and tuple(q_scale_tril.shape[-2:]) == (d, d):
        return False
    raise ValueError(
        "q_scale_tril must be a std [..., d] or a lower Cholesky factor [..., d, d] matching "
        f"q_mean [..., d]; got q_mean {tuple(q_mean.shape)} and q_scale_tril "
        f"{tuple(q_scale_tril.shape)}"
    )


def as_bound(value: float | Tensor, like: Tensor) -> Tensor:
    """A bound (float or tensor) as a tensor of ``like``'s dtype and device."""
    return torch.as_tensor(value, dtype=like.dtype, device=like.device)


def check_min_entropy(min_entropy: float | Tensor, n: int) -> None:
    """Check a soft-max entropy bound: ``min_entropy <= log n`` for ``n`` categories."""
    log_n = math.log(n)
    if isinstance(min_entropy, Tensor):
        if _can_inspect(min_entropy) and not bool((min_entropy <= log_n + 1e-12).all()):
            raise ValueError(
                f"min_entropy must be <= log(n) = {log_n:.6g} for n = {n} categories "
                f"(allowed range (-inf, log n]), got max {float(min_entropy.max())}"
            )
    elif not min_entropy <= log_n + 1e-12:
        raise ValueError(
            f"min_entropy must be <= log(n) = {log_n:.6g} for n = {n} categories "
            f"(allowed range (-inf, log n]), got {min_entropy}"
        )


def rounding_slack(like: Tensor, bound: float | Tensor, atol: float | None) -> float | Tensor:
    r"""The slack a ``feasible`` check allows: ``atol``, or by default
    $\sqrt{\text{eps}}\,\max(1, |\text{bound}|)$ of ``like``'s dtype (3.5e-4 relative in
    float32, 1.5e-8 in float64): the rounding of the quantity being checked, not a looser bound."""
    if atol is not None:
        if not atol >= 0:
            raise ValueError(f"atol must be >= 0 (allowed range [0, inf)), got {atol}")
        return atol
    root_eps = math.sqrt(torch.finfo(like.dtype).eps)
    if isinstance(bound, Tensor):
        return root_eps * bound.abs().clamp_min(1.0)
    return root_eps * max(1.0, abs(bound))
