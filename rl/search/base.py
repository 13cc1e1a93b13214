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


def rank_utilities(returns: Tensor) -> Tensor:
    r"""Rank-based utilities of the returns, standardized: CMA-ES's recombination weights
    $w_{(i)} = \max\big(0, \log\tfrac{K+1}{2} - \log i\big)$ for the i-th best of K
    samples (the best half weighted, the rest 0), tied returns sharing the mean weight of their
    ranks, then `standardize()`'d (zero mean, unit standard deviation).

    A function of the order of the returns alone, so an update that uses them in Eq. (4) is
    invariant to every strictly increasing transform of f (as CMA-ES is).

    Args:
        returns: ``[B, K]``, higher is better.

    Returns:
        ``[B, K]`` (all 0 where the K returns are equal).
    """
    k = returns.shape[-1]
    ranks = torch.arange(1, k + 1, dtype=returns.dtype)
    weights = (math.log((k + 1) / 2.0) - torch.log(ranks)).clamp_min(0.0)
    order = torch.argsort(returns, dim=-1, descending=True, stable=True)
    w = torch.empty_like(returns).scatter_(-1, order, weights.expand_as(returns).contiguous())
    # ties: the mean weight over each group of equal returns
    same = (returns.unsqueeze(-1) == returns.unsqueeze(-2)).to(returns.dtype)
    w = (same @ w.unsqueeze(-1)).squeeze(-1) / same.sum(-1)
    return standardize(w)[0]


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> str:
    """Return ``value``; raise ``ValueError`` unless it is one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value


class CumulativeStepSize:
    r"""Cumulative step-size adaptation (CSA) of the entropy, inside the KL bound.

    CMA-ES (Hansen and Ostermeier, 2001) grows its step size when successive mean steps point the
    same way and shrinks it when they cancel, comparing the length of an evolution path with its
    length under random selection. CAS-MORE (Hüttenrauch and Neumann, JMLR 2024) sets MORE's
    entropy change from such a path. Here the entropy change $\Delta_t$ of update t (its
    entropy loss $\mathcal H(q_t) - \mathcal H(\pi)$) is set from the path before the update
    and enforced by the projection (an equality, or a band $[\Delta_t - w, \Delta_t + w]$),
    together with $\mathrm{KL}\le\epsilon$:

    * **Step.** The mean step in q's symmetric whitening,
      $\delta_t = \Sigma_q^{-1/2}(\mu_{t+1} - \mu_t)$, has
      $\tfrac12\|\delta_t\|^2 = m_q \le \mathrm{KL} \le \epsilon$: the KL bound, not the
      sampling, fixes its length, at most $\sqrt{2\epsilon}$. The path is therefore normalised
      by that length, $u_t = \delta_t/\sqrt{2\epsilon}$ ($\|u_t\| \le 1$, and $= 1$ when the
      whole budget goes to the mean), where CMA-ES divides by the expected length of a random
      step:
      $p_{t+1} = (1-c)p_t + \sqrt{c(2-c)}\,u_t$.
    * **Reference.** For uncorrelated steps of unit length
      $\mathbb E\|p_t\|^2 = c(2-c)\sum_{j<t}(1-c)^{2j} = 1-(1-c)^{2t}$, so the ratio is
      $\rho_t = \|p_t\|/\sqrt{1-(1-c)^{2t}}$ ($\rho = 1$ before the first step).
    * **Entropy.** $\Delta_t = -g(\rho_t - 1)$, clipped to $[\Delta_-, \Delta_+]$ of
      [`entropy_change_limits`][projection_layers.functional.entropy_change_limits]`(kappa eps,
      d)`: the rescaling alone then costs at most $\kappa\epsilon$ of the KL (about
      $\Delta^2/d$), the rest goes to the mean and the shape. Since $\Delta_t$ must be known
      before the projection runs, it uses the path up to the previous update (a lag of one
      update; CAS-MORE rescales after its update instead, outside its KL bound).

    Args:
        batch: number B of search distributions.
        dim: d.
        eps: the KL bound.
        path: the path's learning rate $c \in (0, 1]$; None: CAS-MORE's $1/(2 + d^{0.7})$.
        gain: $g$, entropy (nats) per unit of $\rho - 1$, ``(0, inf)``.
        kl_share: $\kappa \in (0, 1)$.
        band: the half-width $w \ge 0$ of the entropy band (0: an equality).
    """

    def __init__(
        self,
        batch: int,
        dim: int,
        eps: float,
        dtype: torch.dtype,
        *,
        path: float | None = None,
        gain: float = 1.0,
        kl_share: float = 0.5,
        band: float = 0.0,
        normalize: str = "budget",
    ) -> None:
        from projection_layers.functional import entropy_change_limits

        c = 1.0 / (2.0 + dim**0.7) if path is None else float(path)
        if not 0 < c <= 1:
            raise ValueError(f"csa_path must be in (0, 1], got {path}")
        if not (gain > 0 and math.isfinite(gain)):
            raise ValueError(f"csa_gain must be in (0, inf), got {gain}")
        if not 0 < kl_share < 1:
            raise ValueError(f"csa_kl_share must be in (0, 1), got {kl_share}")
        if not (band >= 0 and math.isfinite(band)):
            raise ValueError(f"csa_band must be in [0, inf), got {band}")
        self.c, self.gain, self.kl_share, self.band = c, float(gain), float(kl_share), float(band)
        self.eps = eps
        self.normalize = check_choice("csa_normalize", normalize, ("budget", "direction"))
        self.limits = entropy_change_limits(kl_share * eps, dim)
        self.p = torch.zeros(batch, dim, dtype=dtype)
        self.t = 0

    def ratio(self) -> Tensor:
        r"""$\rho_t$ ``[B]``."""
        if self.t == 0:
            return torch.ones(self.p.shape[0], dtype=self.p.dtype)
        ref = math.sqrt(-math.expm1(2.0 * self.t * math.log1p(-self.c)))
        return self.p.norm(dim=-1) / ref

    def band_for_update(self) -> tuple[Tensor, Tensor, Tensor]:
        r"""``(target, low, high)`` ``[B]``: $\Delta_t$ and the band the projection enforces,
        inside $[\Delta_-, \Delta_+]$."""
        lo, hi = self.limits
        target = (-self.gain * (self.ratio() - 1.0)).clamp(lo, hi)
        return target, (target - self.band).clamp_min(lo), (target + self.band).clamp_max(hi)

    def diagnostics(self) -> dict[str, Tensor]:
        """`band_for_update()` and `ratio()` under the names of a searcher's ``last_info``:
        ``entropy_target``, ``entropy_low``, ``entropy_high``, ``csa_ratio``."""
        target, low, high = self.band_for_update()
        return {
            "entropy_target": target,
            "entropy_low": low,
            "entropy_high": high,
            "csa_ratio": self.ratio(),
        }

    def step(self, q_mean: Tensor, q_tril: Tensor, new_mean: Tensor) -> None:
        """Add the update's mean step ``q_mean -> new_mean`` (``[B, d]``) to the path."""
        cov = q_tril @ q_tril.mT
        vals, vecs = torch.linalg.eigh(0.5 * (cov + cov.mT))
        diff = (vecs.mT @ (new_mean - q_mean).unsqueeze(-1)).squeeze(-1)
        delta = vecs @ (diff / vals.clamp_min(torch.finfo(vals.dtype).tiny).sqrt()).unsqueeze(-1)
        delta = delta.squeeze(-1)
        if self.normalize == "budget":
            u = delta / math.sqrt(2.0 * self.eps)
        else:
            length = delta.norm(dim=-1, keepdim=True)
            u = torch.where(
                length > 0, delta / length.clamp_min(torch.finfo(length.dtype).tiny), 0.0
            )
        self.p = (1.0 - self.c) * self.p + math.sqrt(self.c * (2.0 - self.c)) * u
        self.t += 1
