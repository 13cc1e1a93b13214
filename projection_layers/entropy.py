r"""Entropy projections of Prop. 1 (equality) and Prop. 2 (inequality).

With :math:`h(\lambda, c) = \tfrac d2\log(2\pi e) + \sum_i\lambda_i - c` (Eq. 5), the entropy of a
diagonal Gaussian whose log-stds are :math:`\lambda` is :math:`c + h`.

* Prop. 1: :math:`\log\sigma_i = \lambda_i - h/d` gives :math:`\mathcal H = c` exactly, for any
  :math:`\lambda`; and :math:`\lambda_i = \log\sigma_i` recovers every Gaussian of entropy c.
* Prop. 2: :math:`\log\sigma_i = \max(\lambda_i, \lambda_i - h/d) = \lambda_i + \max(0, -h)/d`
  gives :math:`\mathcal H \ge c`, and is the identity where the bound already holds (h >= 0).

For a full covariance with Cholesky factor A the same shift is applied to :math:`\log A_{ii}` only
(the entropy depends on the diagonal of A alone); the strictly lower part is kept.
The shift is one scalar per batch element, so every step is a plain differentiable torch op
(piecewise linear in lambda, hence also twice differentiable almost everywhere).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._fast import entropy_projection_diag_fast
from .gaussian import LOG_2PI_E
from .validation import as_bound, is_plain_eager


def entropy_shift(lam: Tensor, min_entropy: float | Tensor, equality: bool = False) -> Tensor:
    r"""The shift :math:`s` added to every :math:`\lambda_i` by Prop. 1 or 2, ``[...]``.

    Args:
        lam: log-diagonal :math:`\lambda` ``[..., d]``.
        min_entropy: the target c (float or tensor broadcasting with ``lam[..., 0]``).
        equality: Prop. 1 (:math:`s = -h/d`) if True, else Prop. 2 (:math:`s = \max(0,-h)/d`).
    """
    d = lam.shape[-1]
    h = 0.5 * d * LOG_2PI_E + lam.sum(-1) - as_bound(min_entropy, lam)
    return -h / d if equality else torch.relu(-h) / d


def entropy_loss_shift(lam: Tensor, q_log_std: Tensor, beta: float | Tensor) -> Tensor:
    r"""Prop. 2's shift for the bound of Eq. 3, :math:`\mathcal H(\pi) \ge \mathcal H(q) - \beta`,
    with q diagonal (or its Cholesky diagonal) given by ``q_log_std [..., d]``; ``[...]``."""
    d = lam.shape[-1]
    return entropy_shift(lam, 0.5 * d * LOG_2PI_E + q_log_std.sum(-1) - beta)


def projected_log_std(lam: Tensor, min_entropy: float | Tensor, equality: bool = False) -> Tensor:
    r"""Log-stds :math:`\lambda_i + s` of the projected diagonal Gaussian, ``[..., d]``."""
    return lam + entropy_shift(lam, min_entropy, equality).unsqueeze(-1)


def entropy_projection_diag(
    lam: Tensor, min_entropy: float | Tensor, equality: bool = False
) -> Tensor:
    r"""Prop. 1/2 for diagonal Gaussians: unconstrained :math:`\lambda` ``[..., d]`` to a std.

    Args:
        lam: unconstrained log-stds :math:`\lambda` ``[..., d]``.
        min_entropy: the bound c on :math:`\mathcal H(\pi)`.
        equality: if True the entropy equals c exactly (Prop. 1); else it is >= c (Prop. 2).

    Returns:
        The std ``[..., d]``: :math:`\sigma_i = \exp(\max(\lambda_i, \lambda_i - h(\lambda,c)/d))`.
    """
    if lam.dim() < 1 or lam.shape[-1] < 1:
        raise ValueError(f"lam must have shape [..., d] with d >= 1, got {tuple(lam.shape)}")
    if is_plain_eager(lam):
        return entropy_projection_diag_fast(
            lam,
            min_entropy,
            equality,
            lambda x: entropy_shift(x, min_entropy, equality),
            lambda x: projected_log_std(x, min_entropy, equality).exp(),
        )
    return projected_log_std(lam, min_entropy, equality).exp()


def entropy_projection(
    tril_param: Tensor, min_entropy: float | Tensor, equality: bool = False
) -> Tensor:
    r"""Prop. 1/2 for full covariances: an unconstrained ``tril_param`` to a Cholesky factor.

    Args:
        tril_param: ``[..., d, d]``; its diagonal holds :math:`\lambda` (the log of the Cholesky
            diagonal before projection), its strictly lower part the off-diagonal entries of A;
            the upper part is ignored.
        min_entropy: the bound c on :math:`\mathcal H(\pi)`.
        equality: Prop. 1 if True, else Prop. 2.

    Returns:
        The lower Cholesky factor A ``[..., d, d]`` with
        :math:`A_{ii} = \exp(\max(\lambda_i, \lambda_i - h(\lambda, c)/d))`.
    """
    if tril_param.dim() < 2 or tril_param.shape[-1] != tril_param.shape[-2]:
        raise ValueError(f"tril_param must have shape [..., d, d], got {tuple(tril_param.shape)}")
    lam = torch.diagonal(tril_param, dim1=-2, dim2=-1)
    diag = projected_log_std(lam, min_entropy, equality).exp()
    return torch.tril(tril_param, -1) + torch.diag_embed(diag)
