r"""ProjectionPS: direct policy search by gradient ascent through the projection of Sec. 3.

Each update maximizes the importance-sampled objective of Eq. (4),

$$
L(\pi) = \frac1K\sum_{i=1}^K \frac{\pi(\theta_i)}{q(\theta_i)}\, f_i,
\qquad \theta_i\sim q,
$$

over $\pi = g(\text{params})$, where g is
[`GaussianEntropyKLProjection`][projection_layers.GaussianEntropyKLProjection] (eps, beta): every
parameter value maps to a Gaussian with $\mathrm{KL}(\pi\|q)\le\epsilon$ (Eq. 2) and $\mathcal
H(q)-\mathcal H(\pi)\le\beta$ (Eq. 3), so the constrained problem becomes the unconstrained
maximization of $L\circ g$, done with a torch optimizer (Adam by default) started from $g^{-1}(q)$
(``proj.inverse``). The ratio is $\exp(\log\pi(\theta_i) - \log q(\theta_i))$, formed from the
log-densities.

The update runs in q's whitened coordinates $z = A_q^{-1}(\theta - \mu_q)$, where
$q = \mathcal N(0, I)$. KL and entropy differences are invariant under this affine map and
the projection of Sec. 3 is equivariant under it (the entropy step shifts every
$\log A_{ii}$ by the same amount; the KL step interpolates means and covariances linearly),
so the constraint set is the same as in the original coordinates, while the optimizer's step
size no longer depends on q's scale or conditioning.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import Tensor

from projection_layers import GaussianEntropyKLProjection
from projection_layers.functional import gaussian_log_prob
from rl.search.base import SearchDistribution, standardize
from rl.search.samples import importance_sampled_objective, whiten

OptimizerFactory = Callable[..., torch.optim.Optimizer]


class ProjectionPS(SearchDistribution):
    r"""Constraint-space projection direct policy search (Sec. 3, the paper's algorithm).

    Args:
        mean: initial mean ``[d]`` or ``[B, d]``.
        cov: initial covariance ``[d, d]`` or ``[B, d, d]``.
        eps: the KL bound of Eq. (2), ``(0, inf)``.
        beta: the entropy-loss bound of Eq. (3), ``[0, eps)`` (the projection requires
            ``beta < eps``).
        seed: seed of the sampler.
        optimizer: an optimizer class (or factory) called as ``optimizer(params, lr=lr,
            **optimizer_kwargs)``; default `Adam`.
        lr: learning rate, ``(0, inf)``; in whitened units (q's standard deviations per step for
            the mean; log-scale units for the Cholesky diagonal). Default 0.01.
        steps: gradient steps per update, ``>= 1``. Default 100. The defaults were chosen on 22
            held-out toy functions
            ([`random_toy_functions()`][rl.envs.toy_functions.random_toy_functions] with seeds
            100..121, not the Fig. 1 seeds), K = 3 and 9, eps = 0.1, beta = 0.05, 100 iterations,
            over lr in {0.003, 0.01, 0.03, 0.1, 0.3} x steps in {25, 100, 200}: large steps (lr >=
            0.1) over-fit the K-sample objective and did worst; lr = 0.01 with 100 steps reached
            0.89 (K=3) and 0.95 (K=9) of the maximum expected return, within 0.015 of 200-400 steps
            at half the cost.
        optimizer_kwargs: extra keyword arguments of the optimizer.
        standardize_returns: if True (default), the returns of each update are standardized,
            $f \to (f - \bar f)/s_f$ (a baseline and a scale, which make ``lr`` independent
            of the scale of f; the constant baseline changes Eq. (4) by
            $\bar f\cdot\frac1K\sum_i\pi_i/q_i$, whose expectation under q does not depend
            on pi); the standardization is exact for returns of any finite scale. If False,
            Eq. (4) is used with the raw returns: the step then depends on their scale, and
            returns beyond about ``1e150`` overflow the squared gradients of Adam (no update).
        keep_best: if True (default), the update returns the iterate with the highest objective
            among all visited ones (all of them satisfy both bounds); else the last one.
        exact: use the exact-boundary projection (``GaussianEntropyKLProjection(exact=True)``,
            KL exactly eps wherever the bound is active) instead of the closed form of Sec. 3.
        dtype: dtype of the search math.

    Diagnostics (besides ``kl``, ``entropy_loss``, ``objective``): ``surrogate`` (the maximized
    objective, with the standardized returns if so), ``surrogate_gain`` (its increase over q),
    and ``best_step`` (the step of the returned iterate, 0 = q itself).
    """

    def __init__(
        self,
        mean: Tensor,
        cov: Tensor,
        *,
        eps: float = 0.1,
        beta: float = 0.05,
        seed: int | None = None,
        optimizer: OptimizerFactory = torch.optim.Adam,
        lr: float = 0.01,
        steps: int = 100,
        optimizer_kwargs: dict[str, Any] | None = None,
        standardize_returns: bool = True,
        keep_best: bool = True,
        exact: bool = False,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__(mean, cov, eps=eps, seed=seed, dtype=dtype)
        beta = float(beta)
        if not 0 <= beta < self.eps:
            raise ValueError(f"beta must be in [0, eps) = [0, {self.eps}), got {beta}")
        if not (lr > 0 and math.isfinite(lr)):
            raise ValueError(f"lr must be in (0, inf), got {lr}")
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps must be an int >= 1, got {steps!r}")
        self.beta = beta
        self.lr = float(lr)
        self.steps = steps
        self.optimizer = optimizer
        self.optimizer_kwargs = dict(optimizer_kwargs or {})
        self.standardize_returns = bool(standardize_returns)
        self.keep_best = bool(keep_best)
        self.projection = GaussianEntropyKLProjection(self.eps, self.beta, exact=exact)

    def _make_optimizer(self, params: Iterable[Tensor]) -> torch.optim.Optimizer:
        return self.optimizer(params, lr=self.lr, **self.optimizer_kwargs)

    def _update(self, theta: Tensor, returns: Tensor) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        q_mean, q_tril = self._mean, self._scale_tril
        b, d = q_mean.shape
        z = whiten(theta, q_mean, q_tril)
        y = standardize(returns)[0] if self.standardize_returns else returns
        zero = torch.zeros(b, d, dtype=self.dtype)
        eye = torch.eye(d, dtype=self.dtype).expand(b, d, d).contiguous()
        log_q = gaussian_log_prob(z, zero, eye)
        mean_p, tril_p = self.projection.inverse(zero, eye)
        mean_p = mean_p.detach().clone().requires_grad_(True)
        tril_p = tril_p.detach().clone().requires_grad_(True)
        opt = self._make_optimizer([mean_p, tril_p])

        def objective() -> tuple[Tensor, Tensor, Tensor]:
            m, lt = self.projection(mean_p, tril_p, zero, eye)
            return importance_sampled_objective(gaussian_log_prob(z, m, lt), log_q, y), m, lt

        best = torch.full((b,), -math.inf, dtype=self.dtype)
        best_m, best_l = zero, eye
        start = best
        best_step = torch.zeros(b, dtype=torch.long)
        for step in range(self.steps + 1):
            with torch.set_grad_enabled(step < self.steps):
                value, m, lt = objective()
            v = value.detach()
            if step == 0:
                start = v
            better = (v > best) if self.keep_best else torch.ones(b, dtype=torch.bool)
            best = torch.where(better, v, best)
            best_m = torch.where(better[:, None], m.detach(), best_m)
            best_l = torch.where(better[:, None, None], lt.detach(), best_l)
            best_step = torch.where(better, torch.full_like(best_step, step), best_step)
            if step == self.steps:
                break
            opt.zero_grad(set_to_none=True)
            (-value.sum()).backward()
            opt.step()
        new_mean = q_mean + (q_tril @ best_m.unsqueeze(-1)).squeeze(-1)
        new_tril = q_tril @ best_l
        info = {"surrogate": best, "surrogate_gain": best - start, "best_step": best_step}
        return new_mean.detach(), new_tril.detach(), info
