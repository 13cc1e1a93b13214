"""Small numerically safe ops shared by the projections."""

from __future__ import annotations

import torch
from torch import Tensor


def logaddexp(a: Tensor, b: Tensor) -> Tensor:
    r""":math:`\log(e^a + e^b)` with finite first *and second* derivatives for any finite inputs.

    ``torch.logaddexp``'s double backward overflows when :math:`|a - b|` is large (logits of
    :math:`\pm 10^4`) and returns NaN. Here the shift :math:`m = \max(a, b)` is detached: the value
    does not depend on m, so its derivatives are exact and only ever exponentiate
    non-positive numbers.
    """
    m = torch.maximum(a, b).detach()
    return m + torch.log(torch.exp(a - m) + torch.exp(b - m))
