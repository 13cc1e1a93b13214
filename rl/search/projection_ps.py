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
from projection_layers.functional import entropy_band_kl_projection, gaussian_log_prob
from rl.search.base import (
    CumulativeStepSize,
    SearchDistribution,
    check_choice,
    rank_utilities,
    standardize,
)
from rl.search.samples import importance_sampled_objective, whiten

OptimizerFactory = Callable[..., torch.optim.Optimizer]


class ProjectionPS(SearchDistribution):
    r"""Constraint-space projection direct policy search (Sec. 3, the paper's algorithm).

    Args:
        mean: initial mean ``[d]`` or ``[B, d]``.
        cov: initial covariance ``[d, d]`` or ``[B, d, d]``.
        eps: the KL bound of Eq. (2), ``(0, inf)``.
        beta: the entropy-loss bound of Eq. (3), ``[0, eps)`` (the projection requires
            ``beta < eps``); unused (and not checked) with ``step_size="csa"``.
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
            Only with ``step_size="bound"``.
        step_size: how the entropy of the next distribution is set. ``"bound"`` (default): the
            paper's Eq. (3), $\mathcal H(q) - \mathcal H(\pi) \le \beta$. ``"csa"``:
            cumulative step-size adaptation
            ([`CumulativeStepSize`][rl.search.base.CumulativeStepSize]): the entropy loss
            $\Delta_t$ is chosen from the evolution path of the whitened mean steps
            (normalised by $\sqrt{2\epsilon}$, the step length the KL bound allows) and
            enforced with the KL bound by
            [`entropy_band_kl_projection`][projection_layers.functional.entropy_band_kl_projection]
            as $\Delta_t - w \le \mathcal H(q) - \mathcal H(\pi) \le \Delta_t + w$
            (every iterate of the inner solve, so also the returned one); ``beta`` is unused.
        csa_path: the path's rate c in (0, 1]; None: $1/(2 + d^{0.7})$ (CAS-MORE's default).
        csa_gain: entropy change (nats) per unit of the path-length ratio minus 1, (0, inf).
            Default 1, chosen with CAS-MORE on generated quadratics (d = 10, K = 10, 80
            updates, seeds 200-202, not the reported ones) over {0.5, 1, 2}: log10 final gap
            near the optimum -1.14 / -1.35 / -0.83, far ones within 0.15 of each other.
        csa_kl_share: the share kappa in (0, 1) of eps that the rescaling may use; bounds
            $|\Delta_t|$ (about $\sqrt{\kappa\epsilon d}$).
        csa_band: the band's half-width w >= 0 (0: the entropy loss is exactly $\Delta_t$).
        csa_normalize: how a mean step enters the path: ``"budget"`` (default) divides it by
            $\sqrt{2\epsilon}$, so short steps (a bound that is not active, or most of the
            budget spent on the covariance) shrink the distribution; ``"direction"`` uses its
            unit direction. Chosen on generated quadratics (seeds 200-202, CAS-MORE): budget
            was better near the optimum (log10 gap -1.35 against -0.03), direction slightly
            better far from it (+2.05 against +2.11 on the sphere).
        rank_utilities: if True, Eq. (4) uses
            [`rank_utilities`][rl.search.base.rank_utilities] of the returns in place of f
            (CMA-ES's weights, standardized): the update is then invariant to strictly
            increasing transforms of f. Overrides ``standardize_returns``.
        start: where the inner solve starts. ``"q"`` (default): at $g^{-1}(q)$. ``"gradient"``:
            the mean parameter on the KL boundary along the gradient of Eq. (4) at q,
            $\nabla_\mu L|_{\pi=q} = \frac1K\sum_i f_i z_i$ in whitened coordinates
            (the natural gradient, since q's Fisher matrix for the mean is I there), at
            $\sqrt{2\epsilon}\,\nabla/\|\nabla\|$ (the mean step the KL bound allows);
            the projection maps it into the constraint set, so the first iterate is already a
            whole-budget step and fewer ``steps`` are needed.
        dtype: dtype of the search math.

    Diagnostics (besides ``kl``, ``entropy_loss``, ``objective``): ``surrogate`` (the maximized
    objective, with the standardized returns if so), ``surrogate_gain`` (its increase over q),
    and ``best_step`` (the step of the returned iterate, 0 = q itself). With
    ``step_size="csa"`` also ``entropy_target`` ($\Delta_t$), ``entropy_low`` and
    ``entropy_high`` (the band enforced; ``entropy_loss`` lies in it) and ``csa_ratio``
    ($\rho_t$).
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
        step_size: str = "bound",
        csa_path: float | None = None,
        csa_gain: float = 1.0,
        csa_kl_share: float = 0.5,
        csa_band: float = 0.0,
        csa_normalize: str = "budget",
        rank_utilities: bool = False,
        start: str = "q",
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__(mean, cov, eps=eps, seed=seed, dtype=dtype)
        beta = float(beta)
        csa = check_choice("step_size", step_size, ("bound", "csa")) == "csa"
        if not csa and not 0 <= beta < self.eps:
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
        self.step_size = step_size
        # the paper's projection (with step_size="csa" only for the default start, g^{-1}(q))
        self.projection = GaussianEntropyKLProjection(
            self.eps, self.beta if not csa else 0.0, exact=exact
        )
        self.rank_utilities = bool(rank_utilities)
        self.start = check_choice("start", start, ("q", "gradient"))
        self.csa: CumulativeStepSize | None = None
        if self.step_size == "csa":
            if exact:
                raise ValueError("exact=True is only available with step_size='bound'")
            self.csa = CumulativeStepSize(
                self.batch_size,
                self.dim,
                self.eps,
                self.dtype,
                path=csa_path,
                gain=csa_gain,
                kl_share=csa_kl_share,
                band=csa_band,
                normalize=csa_normalize,
            )

    def _make_optimizer(self, params: Iterable[Tensor]) -> torch.optim.Optimizer:
        return self.optimizer(params, lr=self.lr, **self.optimizer_kwargs)

    def _update(self, theta: Tensor, returns: Tensor) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        q_mean, q_tril = self._mean, self._scale_tril
        b, d = q_mean.shape
        z = whiten(theta, q_mean, q_tril)
        if self.rank_utilities:
            y = rank_utilities(returns)
        else:
            y = standardize(returns)[0] if self.standardize_returns else returns
        zero = torch.zeros(b, d, dtype=self.dtype)
        eye = torch.eye(d, dtype=self.dtype).expand(b, d, d).contiguous()
        log_q = gaussian_log_prob(z, zero, eye)
        mean_p, tril_p = self.projection.inverse(zero, eye)
        if self.start == "gradient":
            grad = (y.unsqueeze(-1) * z).mean(-2)
            norm = grad.norm(dim=-1, keepdim=True)
            unit = torch.where(norm > 0, grad / norm.clamp_min(torch.finfo(norm.dtype).tiny), 0.0)
            mean_p = mean_p + math.sqrt(2.0 * self.eps) * unit
        mean_p = mean_p.detach().clone().requires_grad_(True)
        tril_p = tril_p.detach().clone().requires_grad_(True)
        opt = self._make_optimizer([mean_p, tril_p])
        extra: dict[str, Tensor] = {}
        if self.csa is not None:
            extra = self.csa.diagnostics()
            low, high = extra["entropy_low"], extra["entropy_high"]

            def project(mp: Tensor, tp: Tensor) -> tuple[Tensor, Tensor]:
                return entropy_band_kl_projection(mp, tp, zero, eye, self.eps, low, high)
        else:

            def project(mp: Tensor, tp: Tensor) -> tuple[Tensor, Tensor]:
                return self.projection(mp, tp, zero, eye)

        def objective() -> tuple[Tensor, Tensor, Tensor]:
            m, lt = project(mean_p, tril_p)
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
        if self.csa is not None:
            self.csa.step(q_mean, q_tril, new_mean)
        info = {
            "surrogate": best,
            "surrogate_gain": best - start,
            "best_step": best_step,
            **extra,
        }
        return new_mean.detach(), new_tril.detach(), info
