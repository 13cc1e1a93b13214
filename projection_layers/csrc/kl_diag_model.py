r"""PyTorch model of the fused diagonal KL / entropy+KL projection kernel (see kl_diag_math.md).

Every step is a per-row reduction (``sum(-1)``), per-row scalar arithmetic (tensors ``[rows]``) or
an elementwise map (tensors ``[rows, d]``), in the order a row-at-a-time kernel runs them; the
backward is the hand-derived vector-Jacobian product of kl_diag_math.md, not autograd. Row
branches are ``torch.where`` selects on safe operands, so nothing computed for an unused branch
(inf, NaN) ever reaches a result; a C++ kernel uses selects (or ``if`` per row) the same way.

Reference: :func:`projection_layers.functional.entropy_kl_projection` (``entropy=True``) and
:func:`projection_layers.functional.kl_projection` (``entropy=False``), diagonal case. Inputs are
not validated here (the Python wrapper of the kernel does that, as the reference does).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable


def _forward(
    mean: Tensor,
    lam: Tensor,
    q_mean: Tensor,
    q_std: Tensor,
    eps: Tensor,
    beta: Tensor,
    entropy: bool,
) -> tuple[Tensor, Tensor, dict[str, Tensor], dict[str, Tensor]]:
    """Forward steps F1-F6 of kl_diag_math.md.

    Returns ``(new_mean, new_std, saved, info)``: ``saved`` holds the 8 per-row scalars the
    backward needs (S1-S8 of kl_diag_math.md), ``info`` per-row branch flags (tests only).
    """
    d = mean.shape[-1]
    tiny = torch.finfo(mean.dtype).tiny
    zero, one = torch.zeros_like(eps), torch.ones_like(eps)
    # F1: elementwise (1 log) + 2 reductions
    lq = torch.log(q_std)
    a = lam - lq
    delta = mean - q_mean
    w = delta / q_std
    A = a.sum(-1)
    m = 0.5 * (w * w).sum(-1)
    # F2: entropy shift (Prop. 2): h = sum(lam) - sum(log q_std) + beta, s = relu(-h) / d
    if entropy:
        h = A + beta
        s = torch.clamp_min(-h, 0.0) / d
        e = beta - torch.clamp_min(h, 0.0)  # = -sum(rho); exactly beta where the shift is on
    else:
        s = zero
        e = -A
    # F3: elementwise (1 expm1) + 1 reduction
    rho = a + s.unsqueeze(-1)
    x = torch.expm1(2.0 * rho)
    r = 0.5 * x.sum(-1)
    # F4: row scalars: activity and eta2 = num / den, clamped to [0, 1]
    kl = m + r + e
    active = kl > eps
    if entropy:
        e_pos = e >= 0  # clamp_min(0) passes the gradient where e >= 0 (torch: self >= min)
        num = eps - torch.where(e_pos, e, zero)
        den = m + r
    else:
        e_pos = torch.zeros_like(active)
        num = eps
        den = kl
    den_s = torch.where(active, den, one)
    eta_raw = torch.where(active, num / den_s, zero)
    # torch's clamp passes the gradient at both bounds; at eta_raw = 0 exactly (num = 0) the
    # reference's gradient is NaN (log(0) backward), here it is left out
    eta_ok = active & (eta_raw > 0) & (eta_raw <= 1)
    eta = torch.where(active, eta_raw.clamp(0.0, 1.0), torch.full_like(m, 0.5))  # safe: 0.5
    log_keep = torch.log1p(-eta)  # log(1 - eta): -inf at eta = 1 is fine below
    log_eta = torch.log(eta)  # -inf at eta = 0 is fine below
    # F5: elementwise mixing (1 exp, 1 log1p; + 1 exp for the output) + 1 reduction
    b = log_eta.unsqueeze(-1) + 2.0 * rho
    a0 = log_keep.unsqueeze(-1)
    t = torch.exp(-(a0 - b).abs())  # in [0, 1]; 0 when one side is -inf
    log_mix = torch.maximum(a0, b) + torch.log1p(t)  # log((1 - eta) + eta exp(2 rho))
    new_std = torch.where(active.unsqueeze(-1), lq + 0.5 * log_mix, lam + s.unsqueeze(-1)).exp()
    e2 = -0.5 * torch.where(active.unsqueeze(-1), log_mix, 0.0).sum(-1)
    # F6: mean step (1 sqrt per row) and the elementwise mean output
    r2 = eta * r  # = 0.5 sum expm1(log_mix), exactly
    t1 = eps - (r2 + e2)
    move = active & (m > t1)
    ratio_raw = t1 / torch.where(move, m, one)
    ratio_ok = move & (ratio_raw >= tiny) & (ratio_raw <= 1)  # torch clamp: inclusive
    eta1 = torch.where(move, ratio_raw.clamp(tiny, 1.0).sqrt(), one)
    new_mean = torch.where(move.unsqueeze(-1), q_mean + eta1.unsqueeze(-1) * delta, mean)
    saved = dict(
        active=active.to(mean.dtype),  # S1
        s=s.expand_as(m),  # S2 (the shift is on where s > 0)
        eta=torch.where(active, eta, zero),  # S3
        r=r,  # S4
        c_den=torch.where(eta_ok, 1.0 / den_s, zero),  # S5
        c_num=torch.where(eta_ok & e_pos, 1.0 / torch.where(eta_ok, num, one), zero),  # S6
        c_mu=torch.where(ratio_ok, 1.0 / (2.0 * eta1 * torch.where(ratio_ok, m, one)), zero),  # S7
        eta1=eta1,  # S8
    )
    info = dict(
        ent=s > 0,
        active=active,
        move=move,
        e_pos=e_pos,
        eta_low=active & (eta_raw < 0),
        eta_high=active & (eta_raw > 1),
        ratio_clamped=move & ~ratio_ok,
    )
    return new_mean, new_std, saved, info


def _backward(
    g_mean: Tensor,
    g_std: Tensor,
    mean: Tensor,
    lam: Tensor,
    q_mean: Tensor,
    q_std: Tensor,
    new_std: Tensor,
    saved: dict[str, Tensor],
    entropy: bool,
) -> tuple[Tensor, Tensor]:
    """Backward steps B1-B4 of kl_diag_math.md: ``(grad_mean, grad_lam)``."""
    d = mean.shape[-1]
    active = saved["active"] > 0
    s, eta, r, eta1 = saved["s"], saved["eta"], saved["r"], saved["eta1"]
    act = active.unsqueeze(-1)
    # B1: elementwise; x recomputed on active rows (1 log, 1 expm1), or loaded if saved
    delta = mean - q_mean
    rho = lam - torch.log(q_std) + s.unsqueeze(-1)
    x = torch.where(act, torch.expm1(2.0 * rho), 0.0)
    big_e = 1.0 + x  # exp(2 rho)
    y = g_std * new_std
    u = q_std / new_std
    v = torch.where(act, u * u, 1.0)  # 1 / mix
    eta_c = eta.unsqueeze(-1)
    p = torch.where(act, (eta_c * big_e) * v, 1.0)  # 0.5 d log_mix / d rho, in [0, 1]
    q = (eta_c * x) * v  # eta d log_mix / d eta = 1 - 1/mix (0 on inactive rows)
    # B2: 3 reductions (t1_bar first: the other two take it), z = y + t1_bar
    t1_bar = saved["c_mu"] * (g_mean * delta).sum(-1)
    z = y + t1_bar.unsqueeze(-1)
    pz = p * z
    r_qz = (q * z).sum(-1)
    r_pz = pz.sum(-1)
    # B3: per-row adjoint chain
    zeta = 0.5 * r_qz - (eta * r) * t1_bar  # d / d log(eta2)
    den_bar = -zeta * saved["c_den"]
    e_bar = -zeta * saved["c_num"] if entropy else den_bar
    m_bar = den_bar - t1_bar * (eta1 * eta1)
    r_bar = den_bar - eta * t1_bar
    if entropy:
        sum_rho_bar = r_pz + r_bar * (d + 2.0 * r)
        shift = torch.where(s > 0, sum_rho_bar / d, e_bar)
    else:
        shift = e_bar
    # B4: elementwise gradients
    rho_bar = pz + r_bar.unsqueeze(-1) * big_e
    g_lam = rho_bar - shift.unsqueeze(-1)
    w_over_q = (delta / q_std) / q_std  # dm / d mean, without forming q_std^2
    g_mu = eta1.unsqueeze(-1) * g_mean + m_bar.unsqueeze(-1) * w_over_q
    return g_mu, g_lam


class KLDiagProjection(torch.autograd.Function):
    """``apply(mean, lam, q_mean, q_std, eps, beta, entropy)`` on ``[rows, d]`` tensors
    (``eps``, ``beta``: ``[rows]``); gradients for ``mean`` and ``lam`` only."""

    @staticmethod
    def forward(ctx, mean, lam, q_mean, q_std, eps, beta, entropy):
        new_mean, new_std, saved, _ = _forward(mean, lam, q_mean, q_std, eps, beta, entropy)
        ctx.entropy = entropy
        ctx.keys = tuple(saved)
        ctx.save_for_backward(mean, lam, q_mean, q_std, new_std, *saved.values())
        return new_mean, new_std

    @staticmethod
    @once_differentiable
    def backward(ctx, g_mean, g_std):
        mean, lam, q_mean, q_std, new_std, *rows = ctx.saved_tensors
        saved = dict(zip(ctx.keys, rows, strict=True))
        if g_mean is None:
            g_mean = torch.zeros_like(mean)
        if g_std is None:
            g_std = torch.zeros_like(new_std)
        g_mu, g_lam = _backward(
            g_mean, g_std, mean, lam, q_mean, q_std, new_std, saved, ctx.entropy
        )
        return g_mu, g_lam, None, None, None, None, None


def _flat(mean, lam, q_mean, q_std, eps, beta):
    d = mean.shape[-1]
    mean, lam, q_mean, q_std = torch.broadcast_tensors(mean, lam, q_mean, q_std)
    batch = mean.shape[:-1]
    eps = torch.as_tensor(eps, dtype=mean.dtype, device=mean.device).expand(batch).reshape(-1)
    beta = torch.as_tensor(beta, dtype=mean.dtype, device=mean.device).expand(batch).reshape(-1)
    flat = [t.reshape(-1, d) for t in (mean, lam, q_mean, q_std)]
    return batch, d, flat, eps, beta


def entropy_kl_diag(mean, lam, q_mean, q_std, eps, beta) -> tuple[Tensor, Tensor]:
    """Model of ``entropy_kl_projection(mean, lam, q_mean, q_std, eps, beta)`` (diagonal)."""
    batch, d, flat, eps, beta = _flat(mean, lam, q_mean, q_std, eps, beta)
    out_mean, out_std = KLDiagProjection.apply(*flat, eps, beta, True)
    return out_mean.reshape(*batch, d), out_std.reshape(*batch, d)


def kl_diag(mean, lam, q_mean, q_std, eps) -> tuple[Tensor, Tensor]:
    """Model of ``kl_projection(mean, lam, q_mean, q_std, eps)`` (diagonal)."""
    batch, d, flat, eps, beta = _flat(mean, lam, q_mean, q_std, eps, 0.0)
    out_mean, out_std = KLDiagProjection.apply(*flat, eps, beta, False)
    return out_mean.reshape(*batch, d), out_std.reshape(*batch, d)


def branches(mean, lam, q_mean, q_std, eps, beta=None) -> dict[str, Tensor]:
    """Per-row branch flags ``[rows]`` of the forward (for tests): ``ent`` (shift active),
    ``active`` (KL bound active), ``move`` (mean moved), ``e_pos`` (e >= 0, entropy rule),
    ``eta_low`` / ``eta_high`` (eta2 clamped to 0 / 1), ``ratio_clamped`` (mean ratio clamped)."""
    entropy = beta is not None
    _, _, flat, eps, beta = _flat(mean, lam, q_mean, q_std, eps, 0.0 if beta is None else beta)
    with torch.no_grad():
        return _forward(*flat, eps, beta, entropy)[3]
