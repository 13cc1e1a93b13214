r"""MORE (Abdolmaleki et al., 2015) with the KL bound of Eq. (2) and the entropy bound of Eq. (3).

Each update fits a quadratic model $\hat f$ of the returns and solves the problem of Sec. 2
for $\hat f$ in closed form (Sec. 4):

$$
\pi(\theta) \propto q(\theta)^{\eta/(\eta+\omega)}
\exp\Big(\frac{\hat f(\theta)}{\eta+\omega}\Big).
$$

**Model.** The samples are whitened with q, $z = A_q^{-1}(\theta-\mu_q)$ (so
$q = \mathcal N(0, I)$ in z), the returns standardized, $y = (f-\bar f)/s_f$, and

$$
\hat y(z) = z^TRz + r^Tz + r_0 = r_0 + \sum_i r_iz_i + \sum_{i\le j} c_{ij}z_iz_j
$$

is fitted by ridge regression, $\min_c \frac1K\|\Phi c - y\|^2 + \lambda\|c_{1:}\|^2$ (the
intercept is not penalized). Each cross term $z_iz_j, i<j$ is one feature, counted once,
so $R_{ii} = c_{ii}$ and $R_{ij} = R_{ji} = c_{ij}/2$.

**Dual.** KL and entropy differences are invariant under the affine map to z, so the update is
solved in z. With $R = U\mathrm{diag}(\rho)U^T$, $\tilde r = U^Tr$,
$a_i = \eta - 2\rho_i$ and $s = \eta + \omega$, the maximizer of the Lagrangian
$\mathbb E_\pi[\hat y] + \eta(\epsilon - \mathrm{KL}(\pi\|q)) + \omega(\beta - \mathcal H(q)
+ \mathcal H(\pi))$ is, in the eigenbasis,

$$
\tilde\mu_i = \tilde r_i / a_i,\qquad \tilde\Sigma_{ii} = s / a_i,
$$

which is a Gaussian iff $\eta > \eta_{\min} = \max(0, 2\rho_{\max})$; a non-concave model
(R not negative definite) is handled, as in MORE, by that lower bound on $\eta$, which
makes $F^{-1} = \eta I - 2R$ positive definite. The dual
$g(\eta,\omega) = \mathbb E_\pi[\hat y] + \eta(\epsilon - \mathrm{KL}) + \omega(\beta -
\mathcal H(q) + \mathcal H(\pi))$ is convex with the analytic gradient
$\partial_\eta g = \epsilon - \mathrm{KL}(\pi\|q)$,
$\partial_\omega g = \beta - (\mathcal H(q) - \mathcal H(\pi))$ (envelope theorem). For
fixed $\eta$ its minimizer over $\omega\ge0$ is in closed form,

$$
\eta + \omega^*(\eta) = \max\Big(\eta,\ \exp\big(\tfrac1d\big(\textstyle\sum_i\log a_i
- 2\beta\big)\big)\Big),
$$

the smallest s for which $\mathcal H(q) - \mathcal H(\pi) = -\tfrac12\sum_i\log(s/a_i)
\le \beta$. What remains is the convex one-dimensional dual $\tilde g(\eta) =
g(\eta, \omega^*(\eta))$ with $\tilde g'(\eta) = \epsilon - \mathrm{KL}$ (partial
minimization keeps convexity), so $\tilde g'' \ge 0$ and the KL along $\omega^*(\eta)$
decreases monotonically in $\eta$. The root of

$$
F(w) = \log\mathrm{KL}(\pi_{\eta}\|q) - \log\epsilon(1-\mathrm{tol}),\qquad
w = -\log(\eta - \eta_{\min}),
$$

increasing in w, is found by safeguarded Newton steps with the analytic $F'(w)$, falling back
to bisection inside a bracket whose left end always satisfies the KL bound (batched), with the
root finder that the projection layers use (``projection_layers._numerics.bracketed_newton``).
In w, F is nearly linear at both ends: $\mathrm{KL} \propto (\eta-\eta_{\min})^{-2}$ near
$\eta_{\min}$ (where $\tilde\mu$ diverges) and $\propto \eta^{-2}$ for large
$\eta$.

**Guarantee.** The entropy bound holds by construction of $\omega^*$. The KL target is
$\epsilon(1-\mathrm{tol})$, and an unconverged solve returns the feasible end of its
bracket. Finally KL and entropy loss of the returned Gaussian are recomputed in the original
coordinates; where either bound is exceeded (a numerical failure) the update falls back to the
bracket's feasible end, and if that also fails, keeps q (``fallback`` is 1 or 2).

References: A. Abdolmaleki, R. Lioutikov, J. Peters, N. Lau, L. P. Reis, G. Neumann,
"Model-Based Relative Entropy Stochastic Search", NeurIPS 2015 (the model, the closed-form
update and its dual); R. Akrour, J. Peters, G. Neumann, "Constraint-Space Projection Direct
Policy Search" (Eqs. 2-3, Sec. 4).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from projection_layers._numerics import bracketed_newton
from projection_layers.functional import gaussian_entropy, gaussian_kl
from rl.search.base import (
    CumulativeStepSize,
    SearchDistribution,
    check_choice,
    check_eps,
    count_steps,
    standardize,
)
from rl.search.samples import whiten


def quadratic_features(z: Tensor) -> Tensor:
    r"""Features $[1, z_1..z_d, z_iz_j\ (i\le j)]$ of the quadratic model, ``[..., p]``.

    ``p = 1 + d + d(d+1)/2``; the quadratic features follow ``torch.triu_indices(d, d)``.
    """
    d = z.shape[-1]
    iu = torch.triu_indices(d, d)
    quad = z[..., iu[0]] * z[..., iu[1]]
    return torch.cat([torch.ones_like(z[..., :1]), z, quad], dim=-1)


def fit_quadratic(z: Tensor, y: Tensor, ridge: float) -> tuple[Tensor, Tensor, Tensor]:
    r"""Ridge regression of $y \approx z^TRz + r^Tz + r_0$, cross terms counted once.

    Solves $(\Phi^T\Phi/K + \lambda D)c = \Phi^Ty/K$ with D the identity without its
    intercept entry (batched, `solve()`; by least squares where that system is numerically
    singular).

    Args:
        z: inputs ``[B, K, d]`` (whitened samples).
        y: targets ``[B, K]``.
        ridge: the penalty $\lambda > 0$.

    Returns:
        ``(R [B, d, d] symmetric, r [B, d], r0 [B])``.
    """
    b, k, d = z.shape
    phi = quadratic_features(z)
    p = phi.shape[-1]
    pen = torch.ones(p, dtype=z.dtype)
    pen[0] = 0.0
    gram = phi.mT @ phi / k + ridge * torch.diag(pen)
    rhs = (phi.mT @ y.unsqueeze(-1)).squeeze(-1) / k
    c, info = torch.linalg.solve_ex(gram, rhs)
    failed = info != 0
    if bool(failed.any()):
        # numerically singular: the samples are quantised to the mean's resolution (a search
        # distribution that shrank below it, where a whitened coordinate is 1e7 or more), so the
        # ridge no longer counts; the least-squares solution of the normal equations instead
        c[failed] = torch.linalg.lstsq(gram[failed], rhs[failed].unsqueeze(-1)).solution[..., 0]
    iu = torch.triu_indices(d, d)
    upper = torch.zeros(b, d, d, dtype=z.dtype)
    upper[:, iu[0], iu[1]] = c[:, 1 + d :]
    return 0.5 * (upper + upper.mT), c[:, 1 : 1 + d], c[:, 0]


def fit_whitened(
    theta: Tensor, returns: Tensor, mean: Tensor, scale_tril: Tensor, ridge: float
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    r"""MORE's model fit: `fit_quadratic` on the samples whitened with ``mean``/``scale_tril``
    and the standardized returns (`standardize`).

    Args:
        theta: ``[B, K, d]``.
        returns: ``[B, K]``.
        mean: ``[B, d]``.
        scale_tril: ``[B, d, d]``.
        ridge: the ridge penalty (> 0).

    Returns:
        ``(R [B, d, d], r [B, d], r0 [B], mean [B, 1], scale [B, 1])``: the model of the
        standardized returns in whitened coordinates and the standardization
        $f = \bar f + s_f y$.
    """
    z = whiten(theta, mean, scale_tril)
    y, y_mean, y_scale = standardize(returns)
    big_r, small_r, r0 = fit_quadratic(z, y, ridge)
    return big_r, small_r, r0, y_mean, y_scale


def quadratic_model(
    theta: Tensor, returns: Tensor, mean: Tensor, scale_tril: Tensor, ridge: float = 1e-6
) -> tuple[Tensor, Tensor, Tensor]:
    r"""MORE's model in the original coordinates and return units:
    $\hat f(\theta) = \theta^TR\theta + r^T\theta + r_0$.

    Fitted as in `MORE` (whitened with ``mean``/``scale_tril``, standardized returns,
    ridge), then mapped back: with $M = A^{-1}$ and the standardization
    $f = \bar f + s_f y$, $R = s_fM^TR_zM$, $r = s_fM^Tr_z - 2R\mu$,
    $r_0 = \bar f + s_f(r_{0,z} - r_z^TM\mu) + \mu^TR\mu$.

    Args:
        theta: ``[B, K, d]``.
        returns: ``[B, K]``.
        mean: ``[B, d]`` (the whitening mean, q's).
        scale_tril: ``[B, d, d]`` (q's Cholesky factor).
        ridge: the ridge penalty (> 0).

    Returns:
        ``(R [B, d, d], r [B, d], r0 [B])``.
    """
    rz, lz, cz, y_mean, y_scale = fit_whitened(theta, returns, mean, scale_tril, ridge)
    eye = torch.eye(mean.shape[-1], dtype=mean.dtype).expand_as(scale_tril)
    m = torch.linalg.solve_triangular(scale_tril, eye, upper=False)
    s = y_scale.squeeze(-1)
    big_r = s[:, None, None] * (m.mT @ rz @ m)
    mu = mean.unsqueeze(-1)
    small_r = s[:, None] * (m.mT @ lz.unsqueeze(-1)).squeeze(-1) - 2.0 * (big_r @ mu).squeeze(-1)
    m_mu = (m @ mu).squeeze(-1)
    r0 = (
        y_mean.squeeze(-1)
        + s * (cz - (lz * m_mu).sum(-1))
        + (mu.mT @ big_r @ mu).squeeze(-1).squeeze(-1)
    )
    return big_r, small_r, r0


def more_dual(
    eta: Tensor, omega: Tensor, R: Tensor, r: Tensor, r0: Tensor, eps: float, beta: float
) -> tuple[Tensor, Tensor, Tensor]:
    r"""The MORE dual $g(\eta,\omega)$ for a model in whitened coordinates (q = N(0, I)).

    $g = \mathbb E_\pi[z^TRz + r^Tz + r_0] + \eta(\epsilon - \mathrm{KL}(\pi\|q))
    + \omega(\beta - \mathcal H(q) + \mathcal H(\pi))$ at the Lagrangian maximizer
    $\pi_{\eta,\omega}$; its gradient is $(\epsilon - \mathrm{KL}, \beta -
    \mathcal H(q) + \mathcal H(\pi))$. Differentiable in ``eta`` and ``omega``.

    Args:
        eta: ``[B]``, with $\eta I - 2R$ positive definite.
        omega: ``[B]``, ``>= 0``.
        R: ``[B, d, d]`` symmetric.
        r: ``[B, d]``.
        r0: ``[B]``.
        eps: the KL bound.
        beta: the entropy bound.

    Returns:
        ``(g [B], kl [B], entropy_loss [B])`` of $\pi_{\eta,\omega}$.
    """
    rho, u = torch.linalg.eigh(R)
    rt = (u.mT @ r.unsqueeze(-1)).squeeze(-1)
    a = eta.unsqueeze(-1) - 2.0 * rho
    s = (eta + omega).unsqueeze(-1)
    mu = rt / a
    var = s / a
    log_var = torch.log(s) - torch.log(a)
    kl = 0.5 * (mu.square() + var - 1.0 - log_var).sum(-1)
    loss = -0.5 * log_var.sum(-1)
    expected = (rho * (var + mu.square())).sum(-1) + (rt * mu).sum(-1) + r0
    return expected + eta * (eps - kl) + omega * (beta - loss), kl, loss


class _Solution:
    """MORE's Gaussian (eigenbasis of R, whitened coordinates) at ``eta = eta_min + exp(-w)``,
    with ``omega = omega*(eta)``; ``dkl_dw`` is the derivative of its KL along w.

    ``beta`` bounds the entropy loss from above; ``low`` (None: no bound) from below, which
    makes omega a free-signed multiplier: ``log s = clip(log eta, log s(beta), log s(low))``
    with ``log s(b) = (sum_i log a_i - 2 b)/d``."""

    def __init__(
        self,
        w: Tensor,
        bounds: tuple[Tensor, Tensor],
        rt: Tensor,
        beta: float | Tensor,
        low: float | Tensor | None = None,
    ) -> None:
        d = rt.shape[-1]
        eta_min, gap = bounds
        e = (-w).exp()
        a = gap + e.unsqueeze(-1)
        log_a = torch.log(a)
        self.eta = eta_min + e
        log_s_min = (log_a.sum(-1) - 2.0 * beta) / d
        log_eta = torch.log(self.eta)
        use_min = log_s_min > log_eta
        log_s = torch.where(use_min, log_s_min, log_eta)
        clamped = use_min
        if low is not None:
            log_s_max = (log_a.sum(-1) - 2.0 * low) / d
            use_max = log_s_max < log_s
            log_s = torch.where(use_max, log_s_max, log_s)
            clamped = use_min | use_max
        s = log_s.exp()
        self.omega = torch.where(clamped, s - self.eta, torch.zeros_like(s))
        self.mu = rt / a
        self.log_var = log_s.unsqueeze(-1) - log_a
        self.var = self.log_var.exp()
        self.kl = 0.5 * (self.mu.square() + self.var - 1.0 - self.log_var).sum(-1)
        ds = torch.where(clamped, s * (1.0 / a).sum(-1) / d, torch.ones_like(s))
        dmu = -rt / a.square()
        dvar = ds.unsqueeze(-1) / a - s.unsqueeze(-1) / a.square()
        dkl_deta = (self.mu * dmu).sum(-1) + 0.5 * ((1.0 - 1.0 / self.var) * dvar).sum(-1)
        self.dkl_dw = -dkl_deta * e


def _eta_bounds(rho: Tensor) -> tuple[Tensor, Tensor]:
    """``(eta_min [B], eta_min - 2 rho [B, d])``: the smallest admissible eta,
    ``max(0, 2 max(rho))``, and the eigenvalues of ``eta_min I - 2R``."""
    eta_min = (2.0 * rho.amax(-1)).clamp_min(0.0)
    return eta_min, eta_min.unsqueeze(-1) - 2.0 * rho


def solve_more_dual(
    rho: Tensor,
    rt: Tensor,
    eps: float,
    beta: float | Tensor,
    tol: float = 1e-9,
    max_iter: int = 100,
    low: float | Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    r"""Solve MORE's one-dimensional dual $\tilde g(\eta)$ (module docstring) in
    $w = -\log(\eta - \eta_{\min})$.

    The bracket is $\eta - \eta_{\min} \in [10^{-10}c, 10^{10}c]$ with
    $c = 1 + \max_i|\rho_i| + \|\tilde r\|$ (the model's size); it starts at the bracket's
    middle. Where the KL at the smallest $\eta$ is already below the target, the bound is
    inactive and that $\eta$ is the answer.

    Args:
        rho: eigenvalues of R ``[B, d]``.
        rt: $\tilde r = U^Tr$ ``[B, d]``.
        eps: the KL bound.
        beta: the entropy bound (``inf``: none); a tensor ``[B]`` per element.
        low: a lower bound on the entropy loss ``[B]`` (None: none), with ``beta`` the band of
            the step-size-adapted MORE; `scale_kl()` of both ends must be below
            ``eps * (1 - tol)`` (then the bracket's left end is feasible).
        tol: relative tolerance; the KL target is ``eps * (1 - tol)``, reached within
            ``0.5 * tol * eps``.
        max_iter: the most Newton/bisection iterations.

    Returns:
        ``(w, w_feasible, iterations)``, each ``[B]``: the solution (the root where the solve
        converged, else the feasible end of the bracket), the feasible end of the bracket (KL
        below the target) and the iterations per element.
    """
    size = 1.0 + rho.abs().amax(-1) + rt.norm(dim=-1)
    lo = -torch.log(1e10 * size)
    hi = -torch.log(1e-10 * size)
    target = eps * (1.0 - tol)
    log_target = math.log(target)
    bounds = _eta_bounds(rho)

    def fn(w: Tensor) -> tuple[Tensor, Tensor]:
        sol = _Solution(w, bounds, rt, beta, low)
        kl = sol.kl.clamp_min(torch.finfo(w.dtype).tiny)
        return torch.log(kl) - log_target, sol.dkl_dw / kl

    inactive = fn(hi)[0] <= 0
    # |log(KL / target)| <= log1p(x) implies |KL - target| <= x * target = 0.5 * tol * eps
    accept = math.log1p(0.5 * tol / (1.0 - tol))
    accept_t = torch.where(inactive, math.inf, accept)
    counted, iterations = count_steps(fn, accept_t, inactive)
    w, feasible, converged = bracketed_newton(
        counted, lo, hi, max_iter, feasible_end=True, tol=accept_t, start=0.5 * (lo + hi)
    )
    # after an early stop w is the converged point; else it is checked once more
    if not bool(converged.all()):
        w = torch.where(fn(w)[0].abs() <= accept, w, feasible)
    return torch.where(inactive, hi, w), torch.where(inactive, hi, feasible), iterations


class MORE(SearchDistribution):
    r"""MORE with the KL bound $\epsilon$ (Eq. 2) and entropy bound $\beta$ (Eq. 3).

    Note: the original MORE bounds the entropy from below by a schedule
    $\mathcal H(\pi)\ge\gamma$; here, as in Eq. (3) of the paper,
    $\mathcal H(q) - \mathcal H(\pi) \le \beta$ relative to the current q. The model,
    dual and the guarantee that neither bound is ever exceeded are described in the module
    docstring.

    Args:
        mean: initial mean ``[d]`` or ``[B, d]``.
        cov: initial covariance ``[d, d]`` or ``[B, d, d]``.
        eps: the KL bound, ``(0, inf)``.
        beta: the entropy-loss bound, ``[0, inf]`` (``inf``: no entropy bound).
        seed: seed of the sampler.
        ridge: ridge penalty $\lambda$ of the model fit (per sample, on whitened inputs and
            standardized returns), ``(0, inf)``; default ``1e-6``.
        max_iter: the most iterations of the dual solver.
        tol: relative tolerance of the dual solver; the KL target is ``eps * (1 - tol)``.
        step_size: ``"bound"`` (default): Eq. (3) with ``beta``. ``"csa"``: CAS-MORE
            (Hüttenrauch and Neumann, JMLR 2024) inside the KL bound: the entropy loss is set
            by cumulative step-size adaptation
            ([`CumulativeStepSize`][rl.search.base.CumulativeStepSize]) to $\Delta_t$ (or the
            band $[\Delta_t - w, \Delta_t + w]$) and enforced in the dual with a free-signed
            $\omega$: $\log(\eta+\omega) = \mathrm{clip}(\log\eta, \log s(\Delta_t + w),
            \log s(\Delta_t - w))$, $\log s(b) = \frac1d(\sum_i\log a_i - 2b)$, so
            the KL bound and the entropy rule hold together (CAS-MORE rescales the covariance
            after its update instead); ``beta`` is unused.
        csa_path: the path's rate, as in [`ProjectionPS`][rl.search.ProjectionPS].
        csa_gain: entropy change per unit of the path-length ratio minus 1, as in ProjectionPS.
        csa_kl_share: the share of eps the rescaling may use, as in ProjectionPS.
        csa_band: the entropy band's half-width (0: an equality), as in ProjectionPS.
        csa_normalize: ``"budget"`` (default, steps divided by sqrt(2 eps)) or
            ``"direction"`` (unit steps), as in ProjectionPS.
        dtype: dtype of the search math.

    Diagnostics (besides ``kl``, ``entropy_loss``, ``objective``): ``eta``, ``omega`` (dual
    variables, in the units of the returns), ``dual`` (g, in the units of the returns),
    ``iterations``, ``fallback`` (0: none, 1: bracket end, 2: kept q) and ``concave`` (whether
    the fitted model is concave); with ``step_size="csa"`` also ``entropy_target``,
    ``entropy_low``, ``entropy_high`` and ``csa_ratio`` as in ProjectionPS.
    """

    def __init__(
        self,
        mean: Tensor,
        cov: Tensor,
        *,
        eps: float = 0.1,
        beta: float = 0.05,
        seed: int | None = None,
        ridge: float = 1e-6,
        max_iter: int = 100,
        tol: float = 1e-9,
        step_size: str = "bound",
        csa_path: float | None = None,
        csa_gain: float = 1.0,
        csa_kl_share: float = 0.5,
        csa_band: float = 0.0,
        csa_normalize: str = "budget",
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__(mean, cov, eps=eps, seed=seed, dtype=dtype)
        beta = float(beta)
        if not beta >= 0:
            raise ValueError(f"beta must be in [0, inf], got {beta}")
        if not (ridge > 0 and math.isfinite(ridge)):
            raise ValueError(f"ridge must be in (0, inf), got {ridge}")
        if max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {max_iter}")
        if not 0 < tol < 0.5:
            raise ValueError(f"tol must be in (0, 0.5), got {tol}")
        check_eps(eps)
        self.beta = beta
        self.ridge = float(ridge)
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.step_size = check_choice("step_size", step_size, ("bound", "csa"))
        self.csa: CumulativeStepSize | None = None
        if self.step_size == "csa":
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
        self._low: Tensor | None = None  # the band of the current update (csa), else None
        self._high: float | Tensor = self.beta

    def _update(self, theta: Tensor, returns: Tensor) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        big_r, small_r, r0, y_mean, y_scale = fit_whitened(
            theta, returns, self._mean, self._scale_tril, self.ridge
        )
        rho, vecs = torch.linalg.eigh(big_r)
        rt = (vecs.mT @ small_r.unsqueeze(-1)).squeeze(-1)
        extra: dict[str, Tensor] = {}
        if self.csa is not None:
            extra = self.csa.diagnostics()
            self._low, self._high = extra["entropy_low"], extra["entropy_high"]
        w, w_feasible, iters = solve_more_dual(
            rho, rt, self.eps, self._inner_beta(), self.tol, self.max_iter, self._inner_low()
        )
        new_mean, new_tril, sol, fallback = self._new_distribution(w, w_feasible, rho, vecs, rt)
        if self.csa is not None:
            self.csa.step(self._mean, self._scale_tril, new_mean)
        scale = y_scale.squeeze(-1)
        # the entropy term of the Lagrangian with the bound that omega's sign makes active
        active_bound = (
            self._high
            if self._low is None
            else torch.where(sol.omega >= 0, torch.as_tensor(self._high), self._low)
        )
        g, _, _ = more_dual(sol.eta, sol.omega, big_r, small_r, r0, self.eps, active_bound)
        info = {
            "eta": sol.eta * scale,
            "omega": sol.omega * scale,
            "dual": y_mean.squeeze(-1) + scale * g,
            "iterations": iters,
            "fallback": fallback,
            "concave": rho.amax(-1) < 0,
            **extra,
        }
        return new_mean, new_tril, info

    def _inner_beta(self) -> float | Tensor:
        """The entropy bound the dual is solved for: beta (or the band's upper end) less a
        rounding slack, so that the Gaussian rebuilt in the original coordinates still satisfies
        it; an equality (band of width 0) is solved as it is."""
        if self._low is None:
            return max(self.beta - self._slack, 0.0)
        high = torch.as_tensor(self._high)
        return torch.where(high > self._low, high - self._slack, high)

    def _inner_low(self) -> Tensor | None:
        """The band's lower end plus the slack (None without a band)."""
        if self._low is None:
            return None
        return torch.where(self._high > self._low, self._low + self._slack, self._low)

    @property
    def _slack(self) -> float:
        """Rounding allowance of the bounds: 100 ulp of 1."""
        return 100.0 * torch.finfo(self.dtype).eps

    def _new_distribution(
        self, w: Tensor, w_feasible: Tensor, rho: Tensor, vecs: Tensor, rt: Tensor
    ) -> tuple[Tensor, Tensor, _Solution, Tensor]:
        """The new ``(mean, scale_tril)``, the dual solution they come from and the fallback
        code: the solution at w where both bounds hold in the original coordinates, else at
        the bracket's feasible end, else q."""
        q_mean, q_tril = self._mean, self._scale_tril
        bounds = _eta_bounds(rho)
        sol = _Solution(w, bounds, rt, self._inner_beta(), self._inner_low())
        new_mean, new_tril, feasible = self._gaussian(sol, vecs)
        fallback = torch.zeros(w.shape, dtype=torch.long)
        if bool(feasible.all()):
            return new_mean, new_tril, sol, fallback
        safe = _Solution(w_feasible, bounds, rt, self._inner_beta(), self._inner_low())
        safe_mean, safe_tril, safe_ok = self._gaussian(safe, vecs)
        use_safe = ~feasible & safe_ok
        keep_q = ~feasible & ~safe_ok
        new_mean = torch.where(use_safe[:, None], safe_mean, new_mean)
        new_tril = torch.where(use_safe[:, None, None], safe_tril, new_tril)
        new_mean = torch.where(keep_q[:, None], q_mean, new_mean)
        new_tril = torch.where(keep_q[:, None, None], q_tril, new_tril)
        fallback = use_safe.long() + 2 * keep_q.long()
        sol = _Solution(
            torch.where(use_safe, w_feasible, w), bounds, rt, self._inner_beta(), self._inner_low()
        )
        return new_mean, new_tril, sol, fallback

    def _gaussian(self, sol: _Solution, vecs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``sol`` mapped back from q's whitened eigenbasis: ``(mean, scale_tril, feasible)``,
        with ``feasible`` where it is finite and both bounds hold in the original coordinates."""
        q_mean, q_tril = self._mean, self._scale_tril
        d = q_mean.shape[-1]
        slack = self._slack
        mean_z = (vecs @ sol.mu.unsqueeze(-1)).squeeze(-1)
        cov_z = vecs @ torch.diag_embed(sol.var) @ vecs.mT
        lz, info = torch.linalg.cholesky_ex(0.5 * (cov_z + cov_z.mT))
        lz = torch.where((info == 0)[:, None, None], lz, torch.eye(d, dtype=self.dtype))
        new_mean = q_mean + (q_tril @ mean_z.unsqueeze(-1)).squeeze(-1)
        new_tril = q_tril @ lz
        feasible = (
            (info == 0)
            & torch.isfinite(new_mean).all(-1)
            & torch.isfinite(new_tril).all((-2, -1))
            & (gaussian_kl(new_mean, new_tril, q_mean, q_tril) <= self.eps + slack)
        )
        loss = gaussian_entropy(q_tril) - gaussian_entropy(new_tril)
        feasible = feasible & (loss <= self._high + slack)
        if self._low is not None:
            feasible = feasible & (loss >= self._low - slack)
        return new_mean, new_tril, feasible
