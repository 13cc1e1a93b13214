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


def interpolate_log_std(log_std: Tensor, q_log_std: Tensor, eta2: Tensor, active: Tensor) -> Tensor:
    r"""Step 1 of Sec. 3 for diagonal covariances, in log-std space: :math:`\log\sigma'` with
    :math:`\sigma'^2 = (1-\eta_2)\sigma_q^2 + \eta_2\sigma^2` where ``active``, else ``log_std``.

    Computed relative to :math:`\sigma_q^2` with :func:`logaddexp`, on safe operands (eta2 = 1/2
    in inactive rows), so log-std gaps of :math:`\pm 40` stay finite and inactive rows get zero
    gradients.
    """
    eta2_s = torch.where(active, eta2, torch.full_like(eta2, 0.5)).unsqueeze(-1)
    log_mix = logaddexp(torch.log1p(-eta2_s), eta2_s.log() + 2.0 * (log_std - q_log_std))
    return torch.where(active.unsqueeze(-1), q_log_std + 0.5 * log_mix, log_std)


def logaddexp(a: Tensor, b: Tensor) -> Tensor:
    r""":math:`\log(e^a + e^b)` with finite first *and second* derivatives for any finite inputs.

    ``torch.logaddexp``'s double backward overflows when :math:`|a - b|` is large (logits of
    :math:`\pm 10^4`) and returns NaN. Here the shift :math:`m = \max(a, b)` is detached: the value
    does not depend on m, so its derivatives are exact and only ever exponentiate
    non-positive numbers.
    """
    m = torch.maximum(a, b).detach()
    return m + torch.log(torch.exp(a - m) + torch.exp(b - m))
