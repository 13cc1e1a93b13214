"""Fused forward/backward for the two projections that sit on RL hot paths.

:func:`softmax_projection_fast` and :func:`entropy_projection_diag_fast` compute exactly the maps of
:mod:`projection_layers.softmax` and :mod:`projection_layers.entropy`, but as one autograd node
each, with hand-derived backward passes, so that a call costs a few tensor passes instead of the
dozens of small ops (and ``torch.where`` on both sides of every branch) that the reference graph
records. Where a second derivative is requested (``create_graph=True``, as in TRPO's
Fisher-vector products) the backward differentiates the reference graph instead, so higher
derivatives are those of the reference implementation. Inside ``torch.func`` transforms and
``torch.compile`` the callers use the reference implementation directly.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor


def mixture_alpha_cap(dtype: torch.dtype) -> float:
    """Largest mixture weight used: 1 - 64 ulp keeps log(1 - alpha) and 1/(1 - alpha) finite.

    Capping alpha below the closed form only mixes in more of the uniform distribution, which
    raises the entropy (it is non-increasing in alpha), so the bound still holds.
    """
    return 1.0 - 64 * torch.finfo(dtype).eps


class _SoftmaxProjection(torch.autograd.Function):
    r"""Sec. 6 for ``[rows, n]`` logits, branch-free, with the analytic backward.

    With :math:`\pi = \alpha p + (1-\alpha)/n`, :math:`y = \log\pi`,
    :math:`s = \alpha p/\pi = \exp(\log\alpha + \log p - y)`, :math:`\alpha = (L-\beta)/(L-H)`,
    :math:`L = \log n`, :math:`H = -\sum p\log p` and upstream gradient g:
    :math:`\partial/\partial \log p = g s - c\,p(\log p+1)` with
    :math:`c = \partial/\partial H = \frac{\sum g s - \alpha(\sum g - \sum g s)/(1-\alpha)}{L-H}`,
    then the ``log_softmax`` backward maps it to the logits. Rows where the bound holds use
    :math:`\alpha = 1`, :math:`y = \log p`, so :math:`s = 1` and :math:`c = 0` there.
    """

    @staticmethod
    def forward(ctx, logits: Tensor, beta: Tensor, reference: Callable) -> Tensor:
        log_p = torch.log_softmax(logits, dim=-1)
        n = logits.shape[-1]
        log_n = math.log(n)
        p = log_p.exp()
        entropy = -torch.linalg.vecdot(p, log_p)
        active = entropy < beta
        gap = torch.where(active, log_n - entropy, torch.ones_like(entropy))
        alpha = ((log_n - beta) / gap).clamp(0.0, mixture_alpha_cap(p.dtype))
        alpha = torch.where(active, alpha, torch.ones_like(alpha)).unsqueeze(-1)
        mix = torch.addcmul((1.0 - alpha) / n, alpha, p)
        out = torch.where(active.unsqueeze(-1), mix.log(), log_p)
        ctx.reference = reference
        ctx.log_n = log_n
        ctx.save_for_backward(logits, beta, log_p, p, out, alpha, gap, active)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        logits, beta, log_p, p, out, alpha, gap, active = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph: differentiate the reference graph
            with torch.enable_grad():
                ref = ctx.reference(logits, beta)
                (g_logits,) = torch.autograd.grad(ref, logits, grad, create_graph=True)
            return g_logits, None, None
        gs = grad * torch.exp(log_p - out + alpha.log())
        sum_g = grad.sum(-1, keepdim=True)
        sum_gs = gs.sum(-1, keepdim=True)
        rest = torch.where(active.unsqueeze(-1), 1.0 - alpha, torch.ones_like(alpha))
        d_h = (sum_gs - alpha * (sum_g - sum_gs) / rest) / gap.unsqueeze(-1)
        d_h = torch.where(active.unsqueeze(-1), d_h, torch.zeros_like(d_h))
        # d H / d log p = -p (log p + 1)
        d_log_p = torch.addcmul(gs, d_h, torch.addcmul(p, p, log_p), value=-1.0)
        g_logits = torch._log_softmax_backward_data(d_log_p, log_p, -1, logits.dtype)
        return g_logits, None, None


def softmax_projection_fast(logits: Tensor, beta: Tensor, reference: Callable) -> Tensor:
    """One-node version of the soft-max projection; ``reference(logits, beta)`` for 2nd order.

    The node works on a ``[rows, n]`` view; leading dimensions of ``logits`` and ``beta`` broadcast.
    """
    n = logits.shape[-1]
    batch = torch.broadcast_shapes(logits.shape[:-1], beta.shape)
    flat_logits = logits.expand(*batch, n).reshape(-1, n)
    flat_beta = beta.expand(batch).reshape(-1)
    return _SoftmaxProjection.apply(flat_logits, flat_beta, reference).reshape(*batch, n)


class _EntropyProjectionDiag(torch.autograd.Function):
    r"""Prop. 1/2 for diagonal Gaussians, :math:`\sigma = \exp(\lambda + s)`, in one node.

    With :math:`v = g\sigma`: :math:`\partial/\partial\lambda = v - \frac1d\sum_j v_j` where the
    shift is active (always for Prop. 1, where :math:`h < 0` for Prop. 2), else :math:`v`.
    """

    @staticmethod
    def forward(ctx, lam: Tensor, shift: Tensor, active: Tensor, reference: Callable) -> Tensor:
        std = (lam + shift.unsqueeze(-1)).exp()
        ctx.reference = reference
        ctx.save_for_backward(lam, std, active)
        return std

    @staticmethod
    def backward(ctx, grad: Tensor):
        lam, std, active = ctx.saved_tensors
        if torch.is_grad_enabled():
            with torch.enable_grad():
                ref = ctx.reference(lam)
                (g_lam,) = torch.autograd.grad(ref, lam, grad, create_graph=True)
            return g_lam, None, None, None
        v = grad * std
        mean_v = v.mean(-1, keepdim=True)
        g_lam = v - mean_v * active.unsqueeze(-1).to(v.dtype)
        return g_lam.sum_to_size(lam.shape) if g_lam.shape != lam.shape else g_lam, None, None, None


def entropy_projection_diag_fast(
    lam: Tensor, shift: Tensor, active: Tensor, reference: Callable[[Tensor], Tensor]
) -> Tensor:
    """One-node ``exp(lam + shift)``; ``active`` marks rows where the shift depends on ``lam``."""
    return _EntropyProjectionDiag.apply(lam, shift, active, reference)
