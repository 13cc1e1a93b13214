r"""The ask/tell interface shared by [`ProjectionPS`][rl.search.ProjectionPS],
[`REPS`][rl.search.REPS] and [`MORE`][rl.search.MORE].

Each iteration samples K parameters from the current Gaussian search distribution q, evaluates them,
and replaces q by the solution $\pi$ of the problem of Sec. 2: maximize
$\mathbb E_\pi[f]$ (Eq. 1) subject to $\mathrm{KL}(\pi\|q)\le\epsilon$ (Eq. 2) and, for
MORE and ProjectionPS, $\mathcal H(q)-\mathcal H(\pi)\le\beta$ (Eq. 3).

Every algorithm also runs a batch of B independent search distributions at once (mean ``[B, d]``,
cov ``[B, d, d]``); the unbatched case is B = 1 with the batch dimension removed from every input
and output.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from projection_layers.functional import gaussian_entropy, gaussian_kl, gaussian_log_prob
from rl.search.samples import importance_sampled_objective


def check_eps(eps: float) -> float:
    """Return ``eps`` as a float; raise ``ValueError`` unless ``0 < eps < inf``."""
    eps = float(eps)
    if not (eps > 0 and math.isfinite(eps)):
        raise ValueError(f"eps must be in (0, inf), got {eps}")
    return eps


class SearchDistribution:
    """A Gaussian search distribution updated by ask/tell (the base of all three algorithms).

    Args:
        mean: the initial mean, ``[d]`` or, for B independent distributions, ``[B, d]``.
        cov: the initial covariance, ``[d, d]`` or ``[B, d, d]``; symmetric positive definite.
        eps: the KL bound $\\epsilon$ of Eq. (2), in ``(0, inf)``.
        seed: seed of the ``torch.Generator`` used by `ask()` (None: a random seed).
        dtype: floating dtype of all the search math (float64 by default).

    Attributes:
        last_info: the diagnostics of the last `tell()` (None before the first), a dict of
            tensors of shape ``[B]`` (scalars when unbatched); see `tell()`.
        n_updates: number of `tell()` calls so far.
    """

    min_samples: int = 2

    def __init__(
        self,
        mean: Tensor,
        cov: Tensor,
        *,
        eps: float,
        seed: int | None = None,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        if not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating point dtype, got {dtype}")
        self.eps = check_eps(eps)
        self.dtype = dtype
        mean = torch.as_tensor(mean, dtype=dtype).detach().clone()
        cov = torch.as_tensor(cov, dtype=dtype).detach().clone()
        if mean.dim() not in (1, 2) or mean.shape[-1] < 1:
            raise ValueError(
                f"mean must have shape [d] or [B, d] with d >= 1, got {tuple(mean.shape)}"
            )
        self.batched = mean.dim() == 2
        if not self.batched:
            mean, cov = mean.unsqueeze(0), cov.unsqueeze(0)
        b, d = mean.shape
        if tuple(cov.shape) != (b, d, d):
            want = f"[{b}, {d}, {d}]" if self.batched else f"[{d}, {d}]"
            raise ValueError(f"cov must have shape {want} to match mean, got {tuple(cov.shape)}")
        if not (torch.isfinite(mean).all() and torch.isfinite(cov).all()):
            raise ValueError("mean and cov must be finite")
        scale = cov.abs().amax((-2, -1), keepdim=True).clamp_min(torch.finfo(dtype).tiny)
        if not torch.allclose(cov / scale, cov.mT / scale, atol=1e-8, rtol=0):
            raise ValueError("cov must be symmetric")
        scale_tril, info = torch.linalg.cholesky_ex(0.5 * (cov + cov.mT))
        if bool((info != 0).any()):
            raise ValueError("cov must be positive definite (its Cholesky factorization failed)")
        self._mean = mean
        self._scale_tril = scale_tril
        self._generator = torch.Generator()
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(int(seed))
        self.last_info: dict[str, Tensor] | None = None
        self.n_updates = 0

    @property
    def batch_size(self) -> int:
        """Number B of independent search distributions (1 when unbatched)."""
        return self._mean.shape[0]

    @property
    def dim(self) -> int:
        """Dimension d of the search space."""
        return self._mean.shape[-1]

    def _out(self, t: Tensor) -> Tensor:
        return t if self.batched else t.squeeze(0)

    @property
    def mean(self) -> Tensor:
        """The current mean, ``[d]`` or ``[B, d]``."""
        return self._out(self._mean.clone())

    @property
    def scale_tril(self) -> Tensor:
        """Lower Cholesky factor A of the current covariance, ``[d, d]`` or ``[B, d, d]``."""
        return self._out(self._scale_tril.clone())

    @property
    def cov(self) -> Tensor:
        """The current covariance $AA^T$, ``[d, d]`` or ``[B, d, d]``."""
        return self._out(self._scale_tril @ self._scale_tril.mT)

    def ask(self, k: int) -> Tensor:
        """Sample k parameter vectors from the current search distribution.

        Args:
            k: number of samples, ``>= 1``.

        Returns:
            ``[k, d]``, or ``[B, k, d]`` when batched.
        """
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"k must be an int >= 1, got {k!r}")
        b, d = self._mean.shape
        z = torch.randn(b, k, d, generator=self._generator, dtype=self.dtype)
        return self._out(self._mean.unsqueeze(-2) + z @ self._scale_tril.mT)

    def tell(self, theta: Tensor, returns: Tensor) -> dict[str, Tensor]:
        """Update the search distribution from evaluated samples of the current one.

        Args:
            theta: the samples, ``[k, d]`` (``[B, k, d]`` when batched), drawn from the current
                distribution (e.g. by `ask()`); ``k >= min_samples`` (2).
            returns: their returns ``[k]`` (``[B, k]``), higher is better; finite.

        Returns:
            The diagnostics (also stored as `last_info`), each ``[B]`` (scalar when
            unbatched): ``kl`` $\\mathrm{KL}(\\pi\\|q)$ of the new distribution pi against
            the old q, ``entropy_loss`` $\\mathcal H(q) - \\mathcal H(\\pi)$, ``objective``
            the importance-sampled objective L(pi) of Eq. (4) with the raw returns, plus the
            algorithm's own entries (dual variables, iterations, ...).
        """
        theta = torch.as_tensor(theta, dtype=self.dtype)
        returns = torch.as_tensor(returns, dtype=self.dtype)
        b, d = self._mean.shape
        if not self.batched:
            if theta.dim() != 2 or returns.dim() != 1:
                raise ValueError(
                    f"theta must be [k, d] and returns [k], got {tuple(theta.shape)} and "
                    f"{tuple(returns.shape)}"
                )
            theta, returns = theta.unsqueeze(0), returns.unsqueeze(0)
        k = theta.shape[-2] if theta.dim() == 3 else -1
        if theta.dim() != 3 or tuple(theta.shape) != (b, k, d) or tuple(returns.shape) != (b, k):
            raise ValueError(
                f"theta must be [B, k, d] = [{b}, k, {d}] and returns [B, k]; got "
                f"{tuple(theta.shape)} and {tuple(returns.shape)}"
            )
        if k < self.min_samples:
            raise ValueError(f"the number of samples k must be >= {self.min_samples}, got {k}")
        if not (torch.isfinite(theta).all() and torch.isfinite(returns).all()):
            raise ValueError("theta and returns must be finite")
        q_mean, q_tril = self._mean, self._scale_tril
        new_mean, new_tril, info = self._update(theta, returns)
        log_pi = gaussian_log_prob(theta, new_mean, new_tril)
        log_q = gaussian_log_prob(theta, q_mean, q_tril)
        info = {
            "kl": gaussian_kl(new_mean, new_tril, q_mean, q_tril),
            "entropy_loss": gaussian_entropy(q_tril) - gaussian_entropy(new_tril),
            "objective": importance_sampled_objective(log_pi, log_q, returns),
            **info,
        }
        self._mean, self._scale_tril = new_mean.detach(), new_tril.detach()
        self.n_updates += 1
        self.last_info = {key: self._out(v.detach()) for key, v in info.items()}
        return self.last_info

    def _update(self, theta: Tensor, returns: Tensor) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """Compute the new ``(mean [B, d], scale_tril [B, d, d], info)`` from ``[B, k, d]``
        samples and ``[B, k]`` returns of the current distribution."""
        raise NotImplementedError

    def __repr__(self) -> str:
        b = f"B={self.batch_size}, " if self.batched else ""
        return f"{type(self).__name__}({b}d={self.dim}, eps={self.eps})"


def standardize(returns: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    r"""Standardize returns per batch element: $y = (f - \bar f)/s$, for any finite returns.

    The returns are shifted by their maximum and divided by the largest distance from it before
    the mean and standard deviation are taken (with the halved returns, so that the difference
    of two finite returns stays finite): no intermediate overflows or underflows, whatever the
    scale of f, and $c f$ gives the same y as f up to rounding for every $c > 0$.

    Args:
        returns: ``[B, K]``, finite.

    Returns:
        ``(y, mean, scale)`` with ``mean, scale [B, 1]`` in the units of the returns;
        ``scale`` is the (biased) standard deviation. Returns whose standard deviation is at
        most the rounding level ``finfo.eps * max|f|`` count as constant: there ``y = 0`` and
        ``scale = 1``.
    """
    half = 0.5 * returns
    top = half.amax(-1, keepdim=True)
    below = half - top
    width = (-below).amax(-1, keepdim=True)
    unit = torch.where(width > 0, width, torch.ones_like(width))
    e = below / unit
    e_mean = e.mean(-1, keepdim=True)
    e_std = e.std(-1, keepdim=True, correction=0)
    std = (2.0 * e_std) * width
    varies = std > torch.finfo(returns.dtype).eps * returns.abs().amax(-1, keepdim=True)
    scale = torch.where(varies, std, torch.ones_like(std))
    y = torch.where(varies, (e - e_mean) / torch.where(varies, e_std, 1.0), 0.0)
    mean = 2.0 * (top + width * e_mean)
    return y, mean, scale


def count_steps(
    fn: Callable[[Tensor], tuple[Tensor, Tensor]], accept: Tensor, done: Tensor
) -> tuple[Callable[[Tensor], tuple[Tensor, Tensor]], Tensor]:
    """``fn`` of a root solve (``v -> (F(v), F'(v))``) wrapped to count the iterations per
    element: the evaluations before ``|F| <= accept`` first held there (none where ``done``).

    Returns:
        ``(wrapped fn, count)``; ``count`` (long, ``done``'s shape) is updated in place by each
        call of the wrapped fn.
    """
    done = done.clone()
    count = torch.zeros(done.shape, dtype=torch.long)

    def counted(v: Tensor) -> tuple[Tensor, Tensor]:
        val, slope = fn(v)
        done.logical_or_(val.abs() <= accept)
        count.add_((~done).long())
        return val, slope

    return counted, count
