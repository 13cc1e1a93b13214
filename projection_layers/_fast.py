"""Fused forward/backward nodes for the projections on RL and search hot paths.

:func:`softmax_projection_fast`, :func:`entropy_projection_diag_fast`,
:func:`kl_diag_projection_fast` and :func:`softmax_exact_fast` compute exactly the maps of
:mod:`projection_layers.softmax`, :mod:`~projection_layers.entropy`, :mod:`~projection_layers.kl`
(diagonal) and :mod:`~projection_layers.exact`, but as one autograd node each, with hand-derived
backward passes, so that a call costs a few tensor passes instead of the dozens of small ops (and
``torch.where`` on both sides of every branch) that the reference graph records. On CPU
(float32/float64) each node runs one fused C++ kernel per direction
(:mod:`projection_layers._kernels`, SIMD across or along rows); elsewhere, or without the
kernels, the soft-max and entropy nodes run the eager tensor ops below and the others the
reference (same results up to rounding). Where a second derivative is requested
(``create_graph=True``, as in TRPO's Fisher-vector products) the backward differentiates the
reference graph instead, so higher derivatives are those of the reference implementation (the
diagonal KL layers' C++ node calls back into Python for it); the entropy layer's C++ node
(``csrc/autograd_nodes.cpp``) differentiates its own exact formula.
Calls that record no graph run the kernels without a node. Inside ``torch.func`` transforms and
``torch.compile`` the callers use the reference implementation directly.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from types import ModuleType

import torch
from torch import Tensor

from ._kernels import kernels_for
from .gaussian import LOG_2PI_E
from .validation import raise_bad_diagonal

_NO_ROWS: dict[torch.dtype, Tensor] = {}


def mixture_alpha_cap(dtype: torch.dtype) -> float:
    """Largest mixture weight used: 1 - 64 ulp keeps log(1 - alpha) and 1/(1 - alpha) finite.

    Capping alpha below the closed form only mixes in more of the uniform distribution, which
    raises the entropy (it is non-increasing in alpha), so the bound still holds.
    """
    cap = _ALPHA_CAP.get(dtype)
    if cap is None:  # torch.finfo costs as much as a small kernel call: once per dtype
        cap = _ALPHA_CAP[dtype] = 1.0 - 64 * torch.finfo(dtype).eps
    return cap


_ALPHA_CAP: dict[torch.dtype, float] = {}


def _rows_and_bound(
    x: Tensor, bound: float | Tensor
) -> tuple[torch.Size, Tensor, Tensor | None, float]:
    """``x [..., k]`` as ``[rows, k]`` with its bound: one per row (a tensor), or one float.

    Returns ``(batch, flat_x, flat_bound or None, scalar_bound)``; a bound that requires grad
    is always expanded to rows, so that its gradient can flow.
    """
    k = x.shape[-1]
    if _per_row(bound):
        batch = torch.broadcast_shapes(x.shape[:-1], bound.shape)
        flat = x.expand(*batch, k).reshape(-1, k)
    else:  # [rows, k] already (a policy's batch) comes back as it is
        batch, flat = x.shape[:-1], x if x.dim() == 2 else x.reshape(-1, k)
    return (batch, flat, *_row_bound(bound, batch, x))


def _per_row(bound: float | Tensor) -> bool:
    return isinstance(bound, Tensor) and (bound.dim() > 0 or bound.requires_grad)


def _row_bound(
    bound: float | Tensor, batch: torch.Size, like: Tensor
) -> tuple[Tensor | None, float]:
    """A bound as ``[rows]`` (contiguous, in ``like``'s dtype) for ``batch``, or as a float."""
    if _per_row(bound):
        return bound.to(like.dtype).expand(batch).reshape(-1).contiguous(), 0.0
    return None, float(bound)


def _no_rows(dtype: torch.dtype) -> Tensor:
    """An empty tensor: tells a kernel to use its scalar bound."""
    if dtype not in _NO_ROWS:
        _NO_ROWS[dtype] = torch.empty(0, dtype=dtype)
    return _NO_ROWS[dtype]


def _second_order(reference: Callable, x: Tensor, grad: Tensor, *args) -> Tensor:
    """Vector-Jacobian product through the reference graph, differentiable (create_graph)."""
    with torch.enable_grad():
        ref = reference(x, *args)
        (g,) = torch.autograd.grad(ref, x, grad, create_graph=True)
    return g


class _SoftmaxProjectionKernel(torch.autograd.Function):
    """Sec. 6 for ``[rows, n]`` logits in the fused CPU kernels (see :class:`_SoftmaxProjection`
    for the backward formulas, ``csrc/softmax.cpp`` for the code)."""

    @staticmethod
    def forward(ctx, logits, beta_rows, beta, kernels: ModuleType, reference: Callable):
        rows = _no_rows(logits.dtype) if beta_rows is None else beta_rows
        logits = logits.contiguous()
        out, stats = kernels.softmax_projection_forward(
            logits, rows, beta, mixture_alpha_cap(logits.dtype)
        )
        ctx.kernels, ctx.reference, ctx.beta = kernels, reference, beta
        ctx.save_for_backward(logits, beta_rows, stats)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        logits, beta_rows, stats = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph: differentiate the reference graph
            beta = ctx.beta if beta_rows is None else beta_rows
            return _second_order(ctx.reference, logits, grad, beta), None, None, None, None
        g = ctx.kernels.softmax_projection_backward(grad.contiguous(), logits, stats)
        return g, None, None, None, None


class _SoftmaxProjection(torch.autograd.Function):
    r"""Sec. 6 for ``[rows, n]`` logits, branch-free, with the analytic backward (eager ops).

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
        ctx.save_for_backward(logits, beta, log_p, p, out, alpha, gap, active)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        logits, beta, log_p, p, out, alpha, gap, active = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph: differentiate the reference graph
            return _second_order(ctx.reference, logits, grad, beta), None, None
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


def softmax_projection_fast(
    logits: Tensor, beta: float | Tensor, reference: Callable[[Tensor, float | Tensor], Tensor]
) -> Tensor:
    """One-node version of the soft-max projection; ``reference(logits, beta)`` for 2nd order.

    ``beta`` is a float or a tensor broadcasting with ``logits[..., 0]``. The node works on a
    ``[rows, n]`` view.
    """
    n = logits.shape[-1]
    kernels = kernels_for(logits)
    batch, flat, beta_rows, beta_f = _rows_and_bound(logits, beta)
    if kernels is not None and not (flat.requires_grad and torch.is_grad_enabled()):
        # no graph to record: the kernel alone (an autograd.Function costs ~8 us per call)
        rows = _no_rows(flat.dtype) if beta_rows is None else beta_rows
        out = kernels.softmax_projection_forward(
            flat.contiguous(), rows, beta_f, mixture_alpha_cap(flat.dtype)
        )[0]
    elif kernels is not None:
        out = _SoftmaxProjectionKernel.apply(flat, beta_rows, beta_f, kernels, reference)
    else:
        flat_beta = (
            beta_rows if beta_rows is not None else torch.as_tensor(beta_f, dtype=flat.dtype)
        )
        out = _SoftmaxProjection.apply(flat, flat_beta.to(flat.device), reference)
    return out if flat is logits else out.reshape(*batch, n)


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
            return _second_order(ctx.reference, lam, grad), None, None, None
        v = grad * std
        mean_v = v.mean(-1, keepdim=True)
        g_lam = v - mean_v * active.unsqueeze(-1).to(v.dtype)
        return g_lam.sum_to_size(lam.shape) if g_lam.shape != lam.shape else g_lam, None, None, None


def entropy_projection_diag_fast(
    lam: Tensor,
    bound: float | Tensor,
    equality: bool,
    shift_fn: Callable[[Tensor], Tensor],
    reference: Callable[[Tensor], Tensor],
) -> Tensor:
    """One-node ``exp(lam + shift)`` for the bound ``bound`` (broadcasting with ``lam[..., 0]``).

    ``shift_fn(lam)`` is the shift of Prop. 1/2 (eager path) and ``reference(lam)`` the std as an
    autograd graph (second derivatives).
    """
    kernels = kernels_for(lam)
    if kernels is None:
        with torch.no_grad():
            shift = shift_fn(lam)
            active = torch.ones_like(shift, dtype=torch.bool) if equality else shift > 0
        return _EntropyProjectionDiag.apply(lam, shift, active, reference)
    d = lam.shape[-1]
    batch, flat, bound_rows, bound_f = _rows_and_bound(lam, bound)
    rows = _no_rows(flat.dtype) if bound_rows is None else bound_rows
    offset = 0.5 * d * LOG_2PI_E
    if flat.requires_grad and torch.is_grad_enabled():
        # a C++ autograd node (csrc/autograd_nodes.cpp): the Python Function cost more than the
        # kernels at RL batch sizes; its double backward is exact
        std = kernels.entropy_diag_node(flat, rows, bound_f, offset, equality)
    else:  # no graph to record: the kernel alone
        std = kernels.entropy_diag_forward(flat.contiguous(), rows, bound_f, offset, equality)[0]
    return std if flat is lam else std.reshape(*batch, d)


def _kl_diag_kernel(kernels, args: tuple, q_std: Tensor, q_name: str | None) -> list[Tensor]:
    """``kl_diag_forward(*args)`` on ``[rows, d]``: (new mean, new std, E = exp(2 rho), saved
    [9, rows]) (the per-row record of ``csrc/kl_diag.cpp``). Raises ``ValueError`` naming
    ``q_name`` where q_std is not positive and finite (the kernel checks it as it reads it;
    None: no check)."""
    q_ok, outs = kernels.kl_diag_forward(*args)
    if not q_ok and q_name is not None:
        raise_bad_diagonal(q_name, q_std)
    return outs


def _kl_second_order(
    reference: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]],
    mean: Tensor,
    lam: Tensor,
    g_mean: Tensor,
    g_std: Tensor,
    need_mean: bool,
    need_lam: bool,
) -> tuple[Tensor | None, Tensor | None]:
    """The KL node's backward where a graph of it is wanted (create_graph, e.g. TRPO's
    Fisher-vector products): the vector-Jacobian product through ``reference(mean, lam)``,
    itself differentiable, so that higher derivatives are the reference's."""
    needs = (need_mean, need_lam)
    wanted = [t for t, need in zip((mean, lam), needs, strict=True) if need]
    with torch.enable_grad():
        outs = reference(mean, lam)
        grads = iter(
            torch.autograd.grad(outs, wanted, (g_mean, g_std), create_graph=True, allow_unused=True)
        )
    g_m, g_l = (next(grads) if need else None for need in needs)
    return g_m, g_l


def kl_diag_projection_fast(
    mean: Tensor,
    lam: Tensor,
    q_mean: Tensor,
    q_std: Tensor,
    eps: float | Tensor,
    beta: float | Tensor,
    entropy: bool,
    reference: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]],
    refine: Callable[..., Tensor] | None = None,
    q_name: str | None = None,
) -> tuple[Tensor, Tensor] | None:
    """The diagonal ``entropy_kl_projection`` (``entropy=True``) or ``kl_projection`` as one
    fused node, or None where the kernels do not apply (not CPU float32/float64, or gradients
    wanted for q, eps or beta). ``reference(mean, lam)`` gives second derivatives. Where
    ``q_name`` is given, a q_std that is not positive and finite raises ``ValueError`` naming it
    (the callers' check of q, done by the kernel; None: unchecked).

    ``refine(mean, lam, q_mean, q_std, eps, beta, eta, kernels) -> std``, if given, recomputes
    the std of the rows where the closed form lands strictly inside the KL bound (active, mean
    kept), on those rows only (``[k, d]``; eps and beta ``[k]`` or floats; eta ``[k]``: the
    closed form's eta2 on those rows; kernels: the kernel module): the exact-boundary variants
    use it, since everywhere else their result is the closed form's.
    """
    kernels = kernels_for(mean, lam, q_mean, q_std)
    if kernels is None:
        return None
    constants = (q_mean, q_std, eps, beta)
    if any(isinstance(t, Tensor) and t.requires_grad for t in constants):
        return None
    d = q_mean.shape[-1]
    tensors = (mean, lam, q_mean, q_std)
    already_flat = mean.dim() == 2 and mean.shape == lam.shape == q_mean.shape == q_std.shape
    if already_flat:  # [rows, d] (torch.broadcast_shapes is Python code: ~15 us per call)
        batch, flat = mean.shape[:-1], [t.contiguous() for t in tensors]
    else:
        batch = torch.broadcast_shapes(*(t.shape[:-1] for t in tensors))
        flat = [t.expand(*batch, d).reshape(-1, d).contiguous() for t in tensors]
    eps_rows, eps_f = _row_bound(eps, batch, mean)
    beta_rows, beta_f = _row_bound(beta, batch, mean)

    def flat_reference(m: Tensor, lm: Tensor) -> tuple[Tensor, Tensor]:
        outs = reference(m.reshape(*batch, d), lm.reshape(*batch, d))
        return tuple(o.expand(*batch, d).reshape(-1, d) for o in outs)

    no_rows = _no_rows(mean.dtype)  # a kernel's "use the scalar bound"
    args = (
        *flat,
        no_rows if eps_rows is None else eps_rows,
        eps_f,
        no_rows if beta_rows is None else beta_rows,
        beta_f,
        entropy,
    )
    if torch.is_grad_enabled() and (mean.requires_grad or lam.requires_grad):
        # a C++ autograd node (csrc/autograd_nodes.cpp): a Python Function cost ~25 us per
        # forward and backward, a quarter of a call at batch 100
        new_mean, new_std, saved = kernels.kl_diag_node(
            *args, q_name, functools.partial(_kl_second_order, flat_reference)
        )
    else:  # no graph to record: the kernel alone (an autograd.Function costs ~20 us per call)
        new_mean, new_std, _, saved = _kl_diag_kernel(kernels, args, flat[3], q_name)
    if refine is not None:
        # rows where the KL bound is active and the mean kept: the closed form lands inside there
        inside = (saved[0] > 0) & (saved[8] == 0)
        eta = saved[2]  # the closed-form eta2 (0 where inactive)
        index = inside.nonzero().squeeze(-1)
        if index.numel() > 0:
            sub_eps = eps_f if eps_rows is None else eps_rows[index]
            sub_beta = beta_f if beta_rows is None else beta_rows[index]
            std_rows = refine(*(t[index] for t in flat), sub_eps, sub_beta, eta[index], kernels)
            new_std = new_std.index_put((index,), std_rows)
    if already_flat:
        return new_mean, new_std
    return new_mean.reshape(*batch, d), new_std.reshape(*batch, d)


class _SoftmaxExactKernel(torch.autograd.Function):
    """The exact soft-max projection (:class:`projection_layers.exact._BoundaryMixture`) on
    ``[rows, n]`` logits in the fused CPU kernels (``csrc/softmax_exact.cpp``): the same bracketed
    Newton steps on log alpha, and the implicit-function backward (also w.r.t. the bounds)."""

    @staticmethod
    def forward(ctx, logits, beta_rows, beta, steps: int, kernels: ModuleType, reference):
        rows = _no_rows(logits.dtype) if beta_rows is None else beta_rows
        out, log_r, v, slope = kernels.softmax_exact_forward(logits.contiguous(), rows, beta, steps)
        ctx.kernels, ctx.reference, ctx.beta = kernels, reference, beta
        ctx.save_for_backward(logits, beta_rows, out, log_r, v, slope)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        logits, beta_rows, out, log_r, v, slope = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph: the reference node is twice differentiable
            with torch.enable_grad():
                beta = beta_rows if beta_rows is not None else ctx.beta
                ref = ctx.reference(logits, beta)
                wanted = [logits] + ([beta_rows] if ctx.needs_input_grad[1] else [])
                grads = torch.autograd.grad(ref, wanted, grad, create_graph=True, allow_unused=True)
            g_beta = grads[1] if ctx.needs_input_grad[1] else None
            return grads[0], g_beta, None, None, None, None
        no_v = _no_rows(grad.dtype)
        g_logits, g_beta = ctx.kernels.softmax_exact_backward(
            grad.contiguous(), no_v, out, log_r, v, slope
        )
        return g_logits, (g_beta if ctx.needs_input_grad[1] else None), None, None, None, None


def softmax_exact_fast(
    logits: Tensor,
    beta: float | Tensor,
    steps: int,
    reference: Callable[[Tensor, float | Tensor], Tensor],
) -> Tensor | None:
    """The exact soft-max projection as one fused node, or None without the kernels."""
    kernels = kernels_for(logits)
    if kernels is None:
        return None
    n = logits.shape[-1]
    batch, flat, beta_rows, beta_f = _rows_and_bound(logits, beta)
    out = _SoftmaxExactKernel.apply(flat, beta_rows, beta_f, steps, kernels, reference)
    return out.reshape(*batch, n)
