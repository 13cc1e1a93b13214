r"""Episode-based REPS (Peters et al., 2010; Deisenroth et al., 2013, Sec. 2.4.3), Sec. 4.

REPS bounds only the KL (Eq. 2). On the K samples $\theta_i \sim q$ with returns
$f_i$, the nonparametric solution puts the weights

$$
p_i = \frac{\exp(f_i/\eta)}{\sum_j \exp(f_j/\eta)}
$$

on the samples, where the temperature $\eta^* > 0$ minimizes the dual

$$
g(\eta) = \eta\epsilon + \eta\log\frac1K\sum_i \exp(f_i/\eta),\qquad
g'(\eta) = \epsilon - \mathrm{KL}(p_\eta\,\|\,u),\qquad
g''(\eta) = \mathrm{Var}_{p_\eta}(f)/\eta^3,
$$

with u the uniform distribution on the samples (the empirical q). So $\eta^*$ makes the
nonparametric KL $\sum_i p_i\log(Kp_i)$ equal to $\epsilon$. Since $g'' \ge 0$, that KL
decreases monotonically in $\eta$: $F(w) = \log\mathrm{KL}(p_\eta\|u) - \log\epsilon$
is increasing in $w = -\log\eta$, and its root is found by safeguarded Newton steps inside a
bracket, falling back to bisection whenever a Newton step leaves it, with the root finder that
the projection layers use
(``projection_layers._numerics.bracketed_newton``; batched, each element with
its own bracket). The dual is solved on standardized returns (the weights only depend on
$f/\eta$ up to a shift), and $\eta$ is reported in the units of the returns.

The next search distribution is the weighted maximum-likelihood Gaussian
$\mu = \sum_i p_i\theta_i$, $\Sigma = \sum_i p_i(\theta_i-\mu)(\theta_i-\mu)^T$.
This step is where REPS leaves the KL ball: the Gaussian KL(pi||q) is recorded in the
diagnostics (``kl``) and is deliberately neither clipped nor corrected.

References: J. Peters, K. Mülling, Y. Altün, "Relative Entropy Policy Search", AAAI 2010;
M. P. Deisenroth, G. Neumann, J. Peters, "A Survey on Policy Search for Robotics", Foundations
and Trends in Robotics 2(1-2), 2013, Sec. 2.4.3 (the episode-based dual above).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from projection_layers._numerics import bracketed_newton
from rl.search.base import SearchDistribution, count_steps, standardize

_LOG_ETA_MIN = math.log(1e-8)
_LOG_ETA_MAX = math.log(1e6)
_COND_REG = 1e-10


def reps_weights(returns: Tensor, eta: Tensor) -> Tensor:
    r"""Sample weights $p_i = \mathrm{softmax}(f/\eta)_i$.

    Formed from the standardized returns, $p = \mathrm{softmax}(y/(\eta/s_f))$ (`standardize`;
    the softmax is shift invariant), so that $f/\eta$ is never formed: finite and exact to
    rounding for any finite returns.

    Args:
        returns: ``[B, K]``.
        eta: temperatures ``[B]`` (> 0), in the units of the returns.

    Returns:
        ``[B, K]``, each row summing to one.
    """
    y, _, scale = standardize(returns)
    return _weights(y, eta / scale.squeeze(-1))


def _weights(y: Tensor, eta: Tensor) -> Tensor:
    """``softmax(y / eta)`` over the samples: ``y [B, K]``, ``eta [B]``."""
    return torch.softmax(y / eta.unsqueeze(-1), dim=-1)


def sample_kl(weights: Tensor) -> Tensor:
    r"""Nonparametric KL $\sum_i p_i\log(Kp_i)$ of the weights against uniform, ``[B]``."""
    k = weights.shape[-1]
    logp = torch.log(weights.clamp_min(torch.finfo(weights.dtype).tiny))
    return (weights * (logp + math.log(k))).sum(-1)


def reps_dual(returns: Tensor, eta: Tensor, eps: float) -> Tensor:
    r"""The REPS dual $g(\eta) = \eta\epsilon + \eta\log\frac1K\sum_i\exp(f_i/\eta)$, ``[B]``.

    Computed stably as $\eta\epsilon + \max f + \eta\log\frac1K\sum_i\exp((f_i-\max f)/\eta)$.
    """
    k = returns.shape[-1]
    top = returns.amax(-1)
    e = eta.unsqueeze(-1)
    lme = torch.logsumexp((returns - top.unsqueeze(-1)) / e, dim=-1) - math.log(k)
    return eta * eps + top + eta * lme


def solve_reps_dual(
    returns: Tensor, eps: float, max_iter: int = 100, tol: float = 1e-10
) -> tuple[Tensor, Tensor]:
    r"""Find $\eta^*$ with $\mathrm{KL}(p_\eta\|u) = \epsilon$ (the dual's minimizer).

    The solve runs on standardized returns $y$ (`standardize`; the weights depend on
    $f/\eta$ only up to a shift, so $\eta_y = \eta/s_f$), in $w = -\log\eta_y$, where
    $F(w) = \log\mathrm{KL}(p\|u) - \log\epsilon$ is increasing:
    $F'(w) = \mathrm{Var}_p(a)/\mathrm{KL}$ with $a = y e^w$ (from
    $g''(\eta) = -\partial_\eta\mathrm{KL} = \mathrm{Var}_p(f)/\eta^3$). In these
    variables F is nearly linear at both ends of the bracket (KL $\approx \mathrm{Var}_u(y)
    e^{2w}/2$ at high temperature; the slope vanishes only as KL saturates at
    $\log(K/\#\arg\max)$), and the root is found by
    ``projection_layers._numerics.bracketed_newton`` in
    $\eta_y \in [10^{-8}, 10^6]$, started from the small-step approximation
    $\eta_y = 1/\sqrt{2\epsilon}$. Where even the smallest temperature of the bracket gives
    a KL below $\epsilon$ (e.g. all returns equal, or the largest return shared by many
    samples), the bound cannot be active and that smallest temperature is returned.

    Args:
        returns: ``[B, K]``.
        eps: the KL bound.
        max_iter: the most Newton/bisection iterations.
        tol: relative tolerance on the KL, $|\mathrm{KL}-\epsilon| \le tol\cdot\epsilon$.

    Returns:
        ``(eta [B], iterations [B])``; eta is in the units of the returns.
    """
    y, _, scale = standardize(returns)
    eta, iterations = _solve_standardized(y, eps, max_iter, tol)
    return eta * scale.squeeze(-1), iterations


def _solve_standardized(y: Tensor, eps: float, max_iter: int, tol: float) -> tuple[Tensor, Tensor]:
    """`solve_reps_dual` on standardized returns ``y``: ``(eta [B] in y's units, iterations)``."""
    b = y.shape[0]
    log_eps = math.log(eps)
    lo = torch.full((b,), -_LOG_ETA_MAX, dtype=y.dtype)
    hi = torch.full((b,), -_LOG_ETA_MIN, dtype=y.dtype)

    def fn(w: Tensor) -> tuple[Tensor, Tensor]:
        a = y * w.exp().unsqueeze(-1)
        weights = _weights(y, (-w).exp())
        kl = sample_kl(weights).clamp_min(torch.finfo(y.dtype).tiny)
        mean_a = (weights * a).sum(-1, keepdim=True)
        var = (weights * (a - mean_a).square()).sum(-1)
        return torch.log(kl) - log_eps, var / kl

    inactive = fn(hi)[0] <= 0
    start = torch.full_like(lo, 0.5 * math.log(2.0 * eps)).clamp(lo + 1e-3, hi - 1e-3)
    # |log(KL / eps)| <= log1p(tol) implies |KL - eps| <= tol * eps
    accept = torch.where(inactive, math.inf, math.log1p(tol))
    counted, iterations = count_steps(fn, accept, inactive)
    w = bracketed_newton(counted, lo, hi, max_iter, tol=accept, start=start)
    w = torch.where(inactive, hi, w)
    return (-w).exp(), iterations


class REPS(SearchDistribution):
    r"""Episode-based REPS with a weighted maximum-likelihood Gaussian fit (Sec. 4).

    Only the KL bound $\epsilon$ is used (REPS has no entropy bound). See the module
    docstring for the dual and its solver.

    Guard of the weighted fit. With 3 samples in 2-D the weighted scatter has rank at most 2 and
    is often numerically singular, and as REPS shrinks the distribution step after step its
    condition number compounds. The covariance is therefore regularized as

    $$
    \Sigma = S + \text{cov\_reg}\cdot\Sigma_q + \Big(\delta\,\frac{\operatorname{tr}(S +
    \text{cov\_reg}\cdot\Sigma_q)}{d} + \big(\epsilon_{mach}\max(1, \|\mu\|_\infty)\big)^2
    \Big) I,\qquad S = \sum_i p_i(\theta_i-\mu)(\theta_i-\mu)^T:
    $$

    a jitter relative to q (``cov_reg``, default 1e-6, invariant to the scale of the problem),
    an isotropic floor at $\delta = 10^{-10}$ of the mean variance, which bounds the
    condition number of $\Sigma$ by about $d/\delta$ so that it stays numerically
    positive definite, and a floor at the resolution of the float format around the mean (below
    it samples are indistinguishable from the mean), so that a collapsed distribution never
    underflows. Should the Cholesky factorization still fail, the isotropic term is multiplied by
    10 (up to 12 times) for the failing elements. These terms only act once REPS has collapsed
    the distribution; the KL violations of the weighted fit are recorded, not clipped.

    Args:
        mean: initial mean ``[d]`` or ``[B, d]``.
        cov: initial covariance ``[d, d]`` or ``[B, d, d]``.
        eps: the KL bound of Eq. (2), ``(0, inf)``.
        seed: seed of the sampler.
        cov_reg: relative jitter of the weighted fit (see above), ``[0, inf)``; default ``1e-6``.
        unbiased: if True, divide the weighted scatter by $1 - \sum_i p_i^2$ (the unbiased
            weighted estimate of Deisenroth et al., 2013) instead of using the maximum-likelihood
            estimate (default, as in Sec. 4 of the paper).
        max_iter: the most iterations of the dual solver.
        tol: relative tolerance of the dual solver on the nonparametric KL.
        dtype: dtype of the search math.

    Diagnostics (besides ``kl``, ``entropy_loss``, ``objective``): ``eta`` (in the units of the
    returns), ``dual`` (g(eta)), ``iterations``, ``sample_kl`` (the nonparametric KL, = eps when
    the bound is active), ``ess`` (the effective sample size $1/\sum_i p_i^2$),
    ``cov_iso`` (the isotropic term added) and ``weights`` (``[B, K]``).
    """

    def __init__(
        self,
        mean: Tensor,
        cov: Tensor,
        *,
        eps: float = 0.1,
        seed: int | None = None,
        cov_reg: float = 1e-6,
        unbiased: bool = False,
        max_iter: int = 100,
        tol: float = 1e-10,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__(mean, cov, eps=eps, seed=seed, dtype=dtype)
        if not (cov_reg >= 0 and math.isfinite(cov_reg)):
            raise ValueError(f"cov_reg must be in [0, inf), got {cov_reg}")
        if max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {max_iter}")
        if not 0 < tol < 1:
            raise ValueError(f"tol must be in (0, 1), got {tol}")
        self.cov_reg = float(cov_reg)
        self.unbiased = bool(unbiased)
        self.max_iter = int(max_iter)
        self.tol = float(tol)

    def _update(self, theta: Tensor, returns: Tensor) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        y, y_mean, y_scale = standardize(returns)
        eta, iters = _solve_standardized(y, self.eps, self.max_iter, self.tol)
        w = _weights(y, eta)
        mean, new_tril, iso = self._weighted_fit(theta, w)
        scale = y_scale.squeeze(-1)
        info = {
            "eta": eta * scale,
            # g is affine in the returns: f = mean + s * y gives g_f(s eta) = mean + s g_y(eta)
            "dual": y_mean.squeeze(-1) + scale * reps_dual(y, eta, self.eps),
            "iterations": iters,
            "sample_kl": sample_kl(w),
            "ess": 1.0 / w.square().sum(-1),
            "cov_iso": iso,
            "weights": w,
        }
        return mean, new_tril, info

    def _weighted_fit(self, theta: Tensor, w: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The guarded weighted maximum-likelihood Gaussian of the class docstring:
        ``(mean [B, d], scale_tril [B, d, d], isotropic term [B])``."""
        q_tril = self._scale_tril
        mean = (w.unsqueeze(-1) * theta).sum(-2)
        diff = theta - mean.unsqueeze(-2)
        scatter = (w.unsqueeze(-1) * diff).mT @ diff
        if self.unbiased:
            denom = (1.0 - w.square().sum(-1)).clamp_min(torch.finfo(w.dtype).eps)
            scatter = scatter / denom[:, None, None]
        cov = scatter + self.cov_reg * (q_tril @ q_tril.mT)
        cov = 0.5 * (cov + cov.mT)
        resolution = torch.finfo(self.dtype).eps * mean.abs().amax(-1).clamp_min(1.0)
        iso = _COND_REG * torch.diagonal(cov, dim1=-2, dim2=-1).mean(-1) + resolution.square()
        eye = torch.eye(self.dim, dtype=self.dtype)
        new_tril, info = torch.linalg.cholesky_ex(cov + iso[:, None, None] * eye)
        for _ in range(12):
            bad = info != 0
            if not bool(bad.any()):
                break
            iso = torch.where(bad, 10.0 * iso, iso)
            new_tril, info = torch.linalg.cholesky_ex(cov + iso[:, None, None] * eye)
        if bool((info != 0).any()):
            raise RuntimeError("REPS: weighted covariance not positive definite after jitter")
        return mean, new_tril, iso
