r"""Entropy bounds for Gaussians: Prop. 1 (equality) and Prop. 2 (inequality).

With $h(\lambda, c) = \tfrac d2\log(2\pi e) + \sum_i\lambda_i - c$ (Eq. 5), the entropy of a
diagonal Gaussian whose log-stds are $\lambda$ is $c + h$.

* Prop. 1: $\log\sigma_i = \lambda_i - h/d$ gives $\mathcal H = c$ exactly, for any
  $\lambda$; and $\lambda_i = \log\sigma_i$ recovers every Gaussian of entropy c.
* Prop. 2: $\log\sigma_i = \max(\lambda_i, \lambda_i - h/d) = \lambda_i + \max(0, -h)/d$
  gives $\mathcal H \ge c$, and is the identity where the bound already holds (h >= 0).

For a full covariance with Cholesky factor A the same shift is applied to $\log A_{ii}$ only
(the entropy depends on the diagonal of A alone); the strictly lower part is kept. The shift is
one scalar per batch element, piecewise linear in $\lambda$: every step is a plain torch op,
differentiable twice, and lands on the bound whenever it is active (the projection is exact).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .gaussian import gaussian_entropy, gaussian_entropy_diag, gaussian_entropy_log_std
from .validation import as_bound, check_finite_bound, check_log_std, rounding_slack


def entropy_shift(
    lam: Tensor,
    min_entropy: float | Tensor,
    equality: bool = False,
    max_entropy: float | Tensor | None = None,
) -> Tensor:
    r"""The shift $s$ added to every $\lambda_i$ by Prop. 1 or 2, ``[...]``.

    With ``max_entropy`` $c_+ \ge c$ it is the two-sided form of Prop. 2,
    $s = (\mathrm{clip}(\mathcal H(\lambda), c, c_+) - \mathcal H(\lambda))/d$: the entropy
    lands in $[c, c_+]$ and is kept where it already lies there ($c_+ = c$ is Prop. 1).

    Args:
        lam: log-diagonal $\lambda$ ``[..., d]``.
        min_entropy: the target c (float or tensor broadcasting with ``lam[..., 0]``).
        equality: Prop. 1 ($s = -h/d$) if True, else Prop. 2 ($s = \max(0,-h)/d$).
        max_entropy: the upper end $c_+$ of a two-sided bound (None: no upper end); not
            together with ``equality``.
    """
    h = gaussian_entropy_log_std(lam) - as_bound(min_entropy, lam)
    if max_entropy is not None:
        if equality:
            raise ValueError("max_entropy must be None when equality=True")
        width = as_bound(max_entropy, lam) - as_bound(min_entropy, lam)
        return (torch.minimum(torch.relu(h), width) - h) / lam.shape[-1]
    return (-h if equality else torch.relu(-h)) / lam.shape[-1]


def entropy_loss_shift(lam: Tensor, q_log_std: Tensor, beta: float | Tensor) -> Tensor:
    r"""Prop. 2's shift for the bound of Eq. 3, $\mathcal H(\pi) \ge \mathcal H(q) - \beta$,
    with q's log-std (or the log of its Cholesky diagonal) ``q_log_std [..., d]``; ``[...]``."""
    return entropy_shift(lam, gaussian_entropy_log_std(q_log_std) - beta)


def entropy_band_shift(lam: Tensor, q_log_std: Tensor, low: Tensor, high: Tensor) -> Tensor:
    r"""The two-sided shift of `entropy_shift()` for $\mathcal H(q) - \mathcal H(\pi) \in
    [\text{low}, \text{high}]$ (the entropy change of the level-set KL step,
    [`entropy_band_kl_projection()`][projection_layers.functional.entropy_band_kl_projection]);
    ``[...]``."""
    h_q = gaussian_entropy_log_std(q_log_std)
    return entropy_shift(lam, h_q - high, max_entropy=h_q - low)


def projected_log_std(lam: Tensor, min_entropy: float | Tensor, equality: bool = False) -> Tensor:
    r"""Log-stds $\lambda_i + s$ of the projected diagonal Gaussian, ``[..., d]``."""
    return lam + entropy_shift(lam, min_entropy, equality).unsqueeze(-1)


def entropy_projection_diag(
    lam: Tensor, min_entropy: float | Tensor, equality: bool = False
) -> Tensor:
    r"""Prop. 1/2 for diagonal Gaussians: unconstrained $\lambda$ ``[..., d]`` to a std.

    Args:
        lam: unconstrained log-stds $\lambda$ ``[..., d]``.
        min_entropy: the bound c on $\mathcal H(\pi)$.
        equality: if True the entropy equals c exactly (Prop. 1); else it is >= c (Prop. 2).

    Returns:
        The std ``[..., d]``: $\sigma_i = \exp(\max(\lambda_i, \lambda_i - h(\lambda,c)/d))$.

    Raises:
        ValueError: if ``lam`` has no last dimension of size >= 1, ``min_entropy`` is not
            finite, or a projected log-std lies outside the range whose ``exp`` is a positive,
            finite number of the dtype (`log_std_range()`, [-87.3, 88.7] in float32).
    """
    if lam.dim() < 1 or lam.shape[-1] < 1:
        raise ValueError(f"lam must have shape [..., d] with d >= 1, got {tuple(lam.shape)}")
    check_finite_bound("min_entropy", min_entropy)
    log_std = projected_log_std(lam, min_entropy, equality)
    check_log_std("lam", log_std)
    return log_std.exp()


def entropy_projection(
    tril_param: Tensor, min_entropy: float | Tensor, equality: bool = False
) -> Tensor:
    r"""Prop. 1/2 for full covariances: an unconstrained ``tril_param`` to a Cholesky factor.

    Args:
        tril_param: ``[..., d, d]``; its diagonal holds $\lambda$ (the log of the Cholesky
            diagonal before projection), its strictly lower part the off-diagonal entries of A;
            the upper part is ignored.
        min_entropy: the bound c on $\mathcal H(\pi)$.
        equality: Prop. 1 if True, else Prop. 2.

    Returns:
        The lower Cholesky factor A ``[..., d, d]`` with
        $A_{ii} = \exp(\max(\lambda_i, \lambda_i - h(\lambda, c)/d))$.

    Raises:
        ValueError: if ``tril_param`` is not ``[..., d, d]``, ``min_entropy`` is not finite, or
            a projected log-diagonal lies outside `log_std_range()` (as in
            `entropy_projection_diag()`).
    """
    if tril_param.dim() < 2 or tril_param.shape[-1] != tril_param.shape[-2]:
        raise ValueError(f"tril_param must have shape [..., d, d], got {tuple(tril_param.shape)}")
    check_finite_bound("min_entropy", min_entropy)
    lam = torch.diagonal(tril_param, dim1=-2, dim2=-1)
    log_diag = projected_log_std(lam, min_entropy, equality)
    check_log_std("tril_param", log_diag)
    return torch.tril(tril_param, -1) + torch.diag_embed(log_diag.exp())


def entropy_feasible(
    scale: Tensor,
    min_entropy: float | Tensor,
    equality: bool = False,
    diagonal: bool = True,
    atol: float | None = None,
) -> Tensor:
    r"""Whether a Gaussian satisfies the bound of Prop. 2 ($\mathcal H \ge c$) or Prop. 1
    ($\mathcal H = c$), up to rounding, per batch element (the entropy computed in float64, the
    slack that of ``scale``'s dtype; False for NaN).

    Args:
        scale: the std ``[..., d]`` (``diagonal=True``) or the Cholesky factor ``[..., d, d]``.
        min_entropy: the bound c.
        equality: check $|\mathcal H - c| \le$ atol instead of $\mathcal H \ge c -$
            atol.
        diagonal: how ``scale`` is given.
        atol: allowed slack; default `rounding_slack()`.

    Returns:
        A bool tensor ``[...]``.
    """
    wide = scale.to(torch.promote_types(scale.dtype, torch.float64))  # conservative: no rounding
    entropy = gaussian_entropy_diag(wide) if diagonal else gaussian_entropy(wide)
    bound = as_bound(min_entropy, entropy)
    slack = rounding_slack(scale, bound, atol)  # the rounding of the output's dtype
    if equality:
        return (entropy - bound).abs() <= slack
    return entropy >= bound - slack
