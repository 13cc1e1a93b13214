r"""Gaussian helpers for the search distributions (full covariance, batched, Cholesky based).

A search distribution :math:`\mathcal N(\mu, \Sigma)` is held as its mean ``[B, d]`` and lower
Cholesky factor :math:`A` ``[B, d, d]`` (:math:`\Sigma = AA^T`). Everything uses triangular solves
and Cholesky diagonals, never an explicit inverse. These functions are deliberately independent of
:mod:`projection_layers`, so that the constraints of the layer are checked by separate code.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

LOG_2PI = math.log(2.0 * math.pi)


def whiten(theta: Tensor, mean: Tensor, scale_tril: Tensor) -> Tensor:
    r"""Whitened samples :math:`z = A^{-1}(\theta - \mu)`.

    Args:
        theta: samples ``[B, k, d]``.
        mean: ``[B, d]``.
        scale_tril: ``[B, d, d]``.

    Returns:
        ``[B, k, d]``; under :math:`\theta \sim \mathcal N(\mu, AA^T)`,
        :math:`z \sim \mathcal N(0, I)`.
    """
    diff = (theta - mean.unsqueeze(-2)).mT
    return torch.linalg.solve_triangular(scale_tril, diff, upper=False).mT


def log_prob(theta: Tensor, mean: Tensor, scale_tril: Tensor) -> Tensor:
    r""":math:`\log\mathcal N(\theta; \mu, AA^T) = -\tfrac12\|A^{-1}(\theta-\mu)\|^2
    - \sum_i\log A_{ii} - \tfrac d2\log 2\pi`.

    Args:
        theta: ``[B, k, d]``.
        mean: ``[B, d]``.
        scale_tril: ``[B, d, d]``.

    Returns:
        ``[B, k]``.
    """
    d = theta.shape[-1]
    z = whiten(theta, mean, scale_tril)
    half_log_det = torch.diagonal(scale_tril, dim1=-2, dim2=-1).log().sum(-1, keepdim=True)
    return -0.5 * z.square().sum(-1) - half_log_det - 0.5 * d * LOG_2PI


def entropy(scale_tril: Tensor) -> Tensor:
    r""":math:`\mathcal H = \tfrac d2\log(2\pi e) + \sum_i \log A_{ii}`, ``[B]``."""
    d = scale_tril.shape[-1]
    diag = torch.diagonal(scale_tril, dim1=-2, dim2=-1)
    return 0.5 * d * (LOG_2PI + 1.0) + diag.log().sum(-1)


def kl(mean: Tensor, scale_tril: Tensor, q_mean: Tensor, q_scale_tril: Tensor) -> Tensor:
    r""":math:`\mathrm{KL}(\pi\|q)` of Sec. 3 for :math:`\pi = \mathcal N(\mu, AA^T)`,
    :math:`q = \mathcal N(\mu_q, A_qA_q^T)`.

    .. math::
        \mathrm{KL} = \tfrac12\big(\|A_q^{-1}(\mu-\mu_q)\|^2 + \|A_q^{-1}A\|_F^2 - d\big)
        + \sum_i \log A_{q,ii} - \sum_i \log A_{ii}.

    Returns:
        ``[B]``.
    """
    d = mean.shape[-1]
    z = torch.linalg.solve_triangular(q_scale_tril, (mean - q_mean).unsqueeze(-1), upper=False)
    rel = torch.linalg.solve_triangular(q_scale_tril, scale_tril, upper=False)
    log_q = torch.diagonal(q_scale_tril, dim1=-2, dim2=-1).log().sum(-1)
    log_p = torch.diagonal(scale_tril, dim1=-2, dim2=-1).log().sum(-1)
    return 0.5 * (z.square().sum((-2, -1)) + rel.square().sum((-2, -1)) - d) + log_q - log_p


def importance_weights(
    theta: Tensor, mean: Tensor, scale_tril: Tensor, q_mean: Tensor, q_scale_tril: Tensor
) -> Tensor:
    r"""Importance weights :math:`\pi(\theta)/q(\theta) = \exp(\log\pi(\theta) - \log q(\theta))`.

    The log-ratio is formed first (the normalizers partly cancel), then exponentiated once.

    Returns:
        ``[B, k]``.
    """
    return torch.exp(log_prob(theta, mean, scale_tril) - log_prob(theta, q_mean, q_scale_tril))


def importance_sampled_objective(weights: Tensor, returns: Tensor) -> Tensor:
    r"""Eq. (4): :math:`L(\pi) = \frac1K\sum_i \frac{\pi(\theta_i)}{q(\theta_i)} f_i`.

    Args:
        weights: :math:`\pi(\theta_i)/q(\theta_i)` ``[B, K]``.
        returns: :math:`f_i` ``[B, K]``.

    Returns:
        ``[B]``.
    """
    return (weights * returns).mean(-1)
