"""Random Gaussians and tolerances shared by the projection-layer tests."""

from __future__ import annotations

import torch
from torch.distributions import Independent, MultivariateNormal, Normal, kl_divergence

from projection_layers.validation import condition_limit, resolution


def random_tril(gen: torch.Generator, batch, d, dtype, log_scale=1.0, off=0.5):
    """A lower Cholesky factor with log-diagonal ~ N(0, log_scale^2) and N(0, off^2 / d) below.

    The 1/sqrt(d) keeps the condition number moderate: random triangular matrices with O(1)
    off-diagonal entries are exponentially ill-conditioned in d (cond 1e19 at d = 26 was seen),
    beyond what float64 can resolve in any KL, ours or torch.distributions'.
    """
    lower = torch.randn(*batch, d, d, generator=gen, dtype=dtype).tril(-1) * (off / d**0.5)
    diag = (torch.randn(*batch, d, generator=gen, dtype=dtype) * log_scale).exp()
    return lower + torch.diag_embed(diag)


def random_tril_param(gen, batch, d, dtype, scale=1.0):
    """An unconstrained tril_param (diagonal = lambda, strictly lower = off-diagonal entries)."""
    return torch.randn(*batch, d, d, generator=gen, dtype=dtype) * scale


def reference_kl(mean, cov_factor, q_mean, q_factor, diagonal):
    """KL(pi || q) from torch.distributions, computed in float64."""
    args = [t.double() for t in (mean, cov_factor, q_mean, q_factor)]
    if diagonal:
        p = Independent(Normal(args[0], args[1]), 1)
        q = Independent(Normal(args[2], args[3]), 1)
    else:
        p = MultivariateNormal(args[0], scale_tril=args[1])
        q = MultivariateNormal(args[2], scale_tril=args[3])
    return kl_divergence(p, q), q.entropy() - p.entropy()


def kl_tol(dtype, eps, d, cond_mean=1.0, cond_cov=1.0):
    """Slack for a bound checked in float64 on an output computed in ``dtype``.

    Rounding, u = 2**-24 (float32) or 2**-53 (float64), enters twice. A mean is only known to an
    ulp of its magnitude, so in units of q's std it is off by ``cond_mean * u`` with
    ``cond_mean = max |mu| / min sigma_q``, which moves the KL by ``sqrt(2 eps d) cond_mean u``;
    and every solve with A_q loses ``cond_cov = cond(A_q)`` ulps, moving the trace term by about
    ``d cond_cov u``. We allow 8x each, plus 1e-12 (float64) or 1e-6 (float32).
    """
    u = 2.0**-24 if dtype == torch.float32 else 2.0**-53
    floor = 1e-6 if dtype == torch.float32 else 1e-12
    return floor + 8 * u * ((2 * eps * d) ** 0.5 * cond_mean + d * cond_cov)


def cov_condition(q_factor, diagonal):
    """cond(A_q) (max over the batch)."""
    if diagonal:
        return float((q_factor.max(-1).values / q_factor.min(-1).values).max())
    return float(torch.linalg.cond(q_factor.double()).max())


def mean_condition(q_mean, q_factor, diagonal):
    """``max |mu_q| / min sigma_q`` (see :func:`kl_tol`)."""
    q_diag = q_factor if diagonal else torch.diagonal(q_factor, dim1=-2, dim2=-1)
    return float(q_mean.abs().max().clamp_min(1.0) / q_diag.min())


def q_in_domain(q_mean, q_factor, diagonal):
    """Whether q lies in the full-covariance layers' domain (any diagonal q does): both numbers
    of ``resolution()`` at most ``condition_limit()`` of the dtype."""
    if diagonal:
        return True
    kappa, rho = resolution(q_factor.double(), q_mean.double())
    limit = condition_limit(q_factor.dtype)
    return bool((kappa <= limit).all() and (rho <= limit).all())


def random_spd(gen: torch.Generator, d: int, log_cond: float = 0.0, dtype=torch.float64):
    """A random symmetric positive definite ``[d, d]`` matrix with eigenvalues spread evenly in
    log over ``exp(+-log_cond / 2)`` (condition number ``exp(log_cond)``), random eigenvectors."""
    q, _ = torch.linalg.qr(torch.randn(d, d, generator=gen, dtype=dtype))
    ev = torch.exp(torch.linspace(-log_cond / 2, log_cond / 2, d, dtype=dtype))
    return q @ torch.diag(ev) @ q.T
