"""Small numerically safe ops shared by the projections."""

from __future__ import annotations

import torch
from torch import Tensor


def shrink_mean(
    mean: Tensor, q_mean: Tensor, m: Tensor, cov_kl: Tensor, eps: Tensor, move: Tensor
) -> Tensor:
    r"""Mean step of Sec. 3: :math:`\mu' = \mu_q + \eta_1(\mu - \mu_q)` with
    :math:`\eta_1 = \sqrt{t_1/m}`, :math:`t_1 = \epsilon - (r' + e')`, where ``move``; the mean
    is kept elsewhere. Safe operands on both sides of each ``torch.where``.
    """
    t1 = eps - cov_kl
    m_safe = torch.where(move, m, torch.ones_like(m))
    ratio = (t1 / m_safe).clamp(torch.finfo(m.dtype).tiny, 1.0)
    eta1 = torch.where(move, ratio.sqrt(), torch.ones_like(m))
    return q_mean + eta1.unsqueeze(-1) * (mean - q_mean)


def logaddexp(a: Tensor, b: Tensor) -> Tensor:
    r""":math:`\log(e^a + e^b)` with finite first *and second* derivatives for any finite inputs.

    ``torch.logaddexp``'s double backward overflows when :math:`|a - b|` is large (logits of
    :math:`\pm 10^4`) and returns NaN. Here the shift :math:`m = \max(a, b)` is detached: the value
    does not depend on m, so its derivatives are exact and only ever exponentiate
    non-positive numbers.
    """
    m = torch.maximum(a, b).detach()
    return m + torch.log(torch.exp(a - m) + torch.exp(b - m))
