r"""Entropy, KL and log-density of Gaussians given by Cholesky factors or standard deviations.

A Gaussian $\mathcal N(\mu, \Sigma)$ on $\mathbb R^d$ is given by its mean ``[..., d]``
and either a lower Cholesky factor ``scale_tril`` $A$ with $\Sigma = AA^T$ and a
positive diagonal ``[..., d, d]``, or, for a diagonal covariance, its standard deviation
``std [..., d]``. Leading dimensions are batch dimensions and broadcast.

The KL of Sec. 3 splits into three parts,

$$
\mathrm{KL}(\pi \| q) = m_q(\mu) + r_q(\Sigma) + e_q(\Sigma),\quad
m_q = \tfrac12 (\mu-\mu_q)^T\Sigma_q^{-1}(\mu-\mu_q),\quad
r_q = \tfrac12(\operatorname{tr}(\Sigma_q^{-1}\Sigma) - d),\quad
e_q = \tfrac12\log\frac{|\Sigma_q|}{|\Sigma|},
$$

the mean, "rotation" and entropy parts. With $M = A_q^{-1}A$ (one triangular solve),
$\operatorname{tr}(\Sigma_q^{-1}\Sigma) = \|M\|_F^2$, and the Mahalanobis term is
$\|A_q^{-1}(\mu-\mu_q)\|^2$; log-determinants come from the Cholesky diagonals. No matrix is
ever inverted.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

LOG_2PI = math.log(2.0 * math.pi)
"""log(2 pi), in the normaliser of a Gaussian density."""

LOG_2PI_E = LOG_2PI + 1.0
"""log(2 pi e): the entropy of N(0, 1) is LOG_2PI_E / 2."""


def gaussian_entropy_log_std(log_std: Tensor) -> Tensor:
    r"""$\mathcal H = \tfrac d2\log(2\pi e) + \sum_i \log\sigma_i$ (Eq. 5 without c).

    Args:
        log_std: log standard deviations ``[..., d]``, or the log of a Cholesky diagonal (the
            entropy depends on the diagonal of A alone).

    Returns:
        The entropy ``[...]``.
    """
    return 0.5 * log_std.shape[-1] * LOG_2PI_E + log_std.sum(-1)


def gaussian_entropy(scale_tril: Tensor) -> Tensor:
    r"""Entropy $\mathcal H(\Sigma) = \tfrac12\log|2\pi e\Sigma|$ of ``N(., A A^T)``.

    Args:
        scale_tril: lower Cholesky factor ``[..., d, d]`` with a positive diagonal.

    Returns:
        The entropy ``[...]``.
    """
    return gaussian_entropy_log_std(torch.diagonal(scale_tril, dim1=-2, dim2=-1).log())


def gaussian_entropy_diag(std: Tensor) -> Tensor:
    """Entropy of a diagonal Gaussian with std ``std [..., d]``; returns ``[...]``."""
    return gaussian_entropy_log_std(std.log())


def gaussian_log_prob(x: Tensor, mean: Tensor, scale_tril: Tensor) -> Tensor:
    r"""$\log\mathcal N(x; \mu, AA^T) = -\tfrac12\|A^{-1}(x-\mu)\|^2 - \sum_i\log A_{ii}
    - \tfrac d2\log 2\pi$, from one triangular solve.

    Args:
        x: points ``[..., k, d]`` (k points per batch element).
        mean: ``[..., d]``.
        scale_tril: ``[..., d, d]``.

    Returns:
        ``[..., k]``.
    """
    d = x.shape[-1]
    z = torch.linalg.solve_triangular(scale_tril, (x - mean.unsqueeze(-2)).mT, upper=False)
    log_det = torch.diagonal(scale_tril, dim1=-2, dim2=-1).log().sum(-1, keepdim=True)
    return -0.5 * z.square().sum(-2) - log_det - 0.5 * d * LOG_2PI


def wide_dtype(dtype: torch.dtype) -> torch.dtype:
    """float64 for float32 (and narrower) inputs: the dtype of the mean part (see `mean_part()`)."""
    return torch.promote_types(dtype, torch.float64)


def mean_part(diff_white: Tensor) -> Tensor:
    r"""$m_q = \tfrac12\|z\|^2$ from the whitened mean offset $z = A_q^{-1}(\mu - \mu_q)$
    ``[..., d]``, ``[...]``.

    Its callers form z in `wide_dtype()` from the inputs cast first: the difference of two
    float32 means is then exact, and $m_q$ neither overflows nor loses the digits of an offset
    of many $\sigma_q$ far from $\mu_q$.
    """
    return 0.5 * diff_white.square().sum(-1)


def mean_part_log_std(mean: Tensor, q_mean: Tensor, q_log_std: Tensor) -> Tensor:
    """`mean_part()` of a diagonal q given by its log-std, in `wide_dtype()`."""
    wide = wide_dtype(mean.dtype)
    return mean_part((mean.to(wide) - q_mean.to(wide)) * torch.exp(-q_log_std.to(wide)))


def whitened_kl_parts(
    mean: Tensor, scale_tril: Tensor, log_diag: Tensor, q_mean: Tensor, q_scale_tril: Tensor
) -> tuple[torch.Size, Tensor, Tensor, Tensor, Tensor, Tensor]:
    r"""`kl_parts()` and its intermediates, given the log-diagonal of ``scale_tril``.

    Returns:
        ``(batch, q_tril, M, m, r, e)``: the broadcast batch shape, ``q_scale_tril`` expanded to it,
        $M = A_q^{-1}A$ ``[*batch, d, d]`` and the three parts ``[*batch]``, m in
        `wide_dtype()` (see `mean_part()`).
    """
    d = mean.shape[-1]
    batch = torch.broadcast_shapes(
        mean.shape[:-1], q_mean.shape[:-1], scale_tril.shape[:-2], q_scale_tril.shape[:-2]
    )
    q_tril = q_scale_tril.expand(*batch, d, d)
    wide = wide_dtype(mean.dtype)
    diff = (mean.to(wide) - q_mean.to(wide)).expand(*batch, d)
    q_wide = q_scale_tril.to(wide).expand(*batch, d, d)  # cast before expanding: no copies
    z = torch.linalg.solve_triangular(q_wide, diff.unsqueeze(-1), upper=False)
    m = mean_part(z.squeeze(-1))
    rel = torch.linalg.solve_triangular(q_tril, scale_tril.expand(*batch, d, d), upper=False)
    r = 0.5 * (rel.square().sum((-2, -1)) - d)
    q_log_diag = torch.diagonal(q_scale_tril, dim1=-2, dim2=-1).log().sum(-1)
    e = (q_log_diag - log_diag.sum(-1)).expand(batch)
    return batch, q_tril, rel, m, r, e


def kl_parts(
    mean: Tensor, scale_tril: Tensor, q_mean: Tensor, q_scale_tril: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    r"""The parts $(m_q, r_q, e_q)$ of $\mathrm{KL}(\pi\|q)$ (Sec. 3).

    Args:
        mean: mean of pi ``[..., d]``.
        scale_tril: Cholesky factor of pi ``[..., d, d]``.
        q_mean: mean of q ``[..., d]``.
        q_scale_tril: Cholesky factor of q ``[..., d, d]``.

    Returns:
        ``(m, r, e)``, each ``[...]`` (broadcast batch shape); their sum is the KL.
    """
    log_diag = torch.diagonal(scale_tril, dim1=-2, dim2=-1).log()
    _, _, _, m, r, e = whitened_kl_parts(mean, scale_tril, log_diag, q_mean, q_scale_tril)
    return m.to(r.dtype), r, e


def kl_parts_log_std(
    mean: Tensor, log_std: Tensor, q_mean: Tensor, q_log_std: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    r"""The parts $(m_q, r_q, e_q)$ of the KL between diagonal Gaussians, from log-stds.

    With $\rho_i = \log\sigma_i - \log\sigma_{q,i}$:
    $r_q = \tfrac12\sum_i (e^{2\rho_i} - 1)$ (with ``expm1``, accurate near q) and
    $e_q = -\sum_i\rho_i$; no ``exp`` of a log-std, so nothing overflows; $m_q$ as
    `mean_part_log_std()`, returned in the input dtype.

    Returns:
        ``(m, r, e)``, each ``[...]``.
    """
    m = mean_part_log_std(mean, q_mean, q_log_std).to(mean.dtype)
    r, e = cov_parts_log_std(log_std, q_log_std)
    shape = torch.broadcast_shapes(m.shape, r.shape)
    return m.expand(shape), r.expand(shape), e.expand(shape)


def cov_parts_log_std(log_std: Tensor, q_log_std: Tensor) -> tuple[Tensor, Tensor]:
    """The parts $(r_q, e_q)$ of `kl_parts_log_std()`, ``[...]`` each."""
    rho = log_std - q_log_std
    return 0.5 * torch.expm1(2.0 * rho).sum(-1), -rho.sum(-1)


def kl_parts_diag(
    mean: Tensor, std: Tensor, q_mean: Tensor, q_std: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """`kl_parts_log_std()` for standard deviations ``std, q_std [..., d]``."""
    return kl_parts_log_std(mean, std.log(), q_mean, q_std.log())


def gaussian_kl(mean: Tensor, scale_tril: Tensor, q_mean: Tensor, q_scale_tril: Tensor) -> Tensor:
    r"""$\mathrm{KL}(\mathcal N(\mu, AA^T)\,\|\,\mathcal N(\mu_q, A_qA_q^T))$, ``[...]``."""
    m, r, e = kl_parts(mean, scale_tril, q_mean, q_scale_tril)
    return m + r + e


def gaussian_kl_diag(mean: Tensor, std: Tensor, q_mean: Tensor, q_std: Tensor) -> Tensor:
    """KL between diagonal Gaussians given by means and standard deviations, ``[...]``."""
    m, r, e = kl_parts_diag(mean, std, q_mean, q_std)
    return m + r + e
