"""``torch.nn.Module`` front-ends of the projections, one small module per constraint.

Each module stores its bounds (``min_entropy`` as a buffer, so it is saved with ``state_dict`` and
moved with ``.to()``) and calls the functional form in [`functional`][projection_layers.functional].
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from ._support import Projection, check_sizes, project
from .entropy import entropy_feasible, entropy_projection, entropy_projection_diag
from .kl import entropy_kl_inverse, entropy_kl_projection, kl_feasible, kl_projection
from .softmax import (
    DEFAULT_METHOD,
    softmax_entropy_feasible,
    softmax_method,
    softmax_projected,
)
from .tempered import bernoulli_entropy, bernoulli_projected, bernoulli_projection
from .validation import as_bound, check_eps_beta, check_positive, rounding_slack


class _BoundMixin(nn.Module):
    """Holds ``min_entropy`` in a float64 buffer (not a parameter) with a float property."""

    _min_entropy: Tensor

    def _init_bound(self, min_entropy: float | Tensor) -> None:
        self.register_buffer(
            "_min_entropy", torch.as_tensor(min_entropy, dtype=torch.float64).clone()
        )

    @property
    def min_entropy(self) -> float | Tensor:
        """The bound in force: a float for a scalar bound, else the tensor."""
        b = self._min_entropy
        return b.item() if b.dim() == 0 else b

    @min_entropy.setter
    def min_entropy(self, value: float | Tensor) -> None:
        self._check_bound(value)
        value = torch.as_tensor(value, dtype=torch.float64, device=self._min_entropy.device)
        if value.shape == self._min_entropy.shape:
            self._min_entropy.copy_(value)
        else:
            self._min_entropy = value.clone()

    def _check_bound(self, value: float | Tensor) -> None:
        if not bool(torch.isfinite(torch.as_tensor(value)).all()):
            raise ValueError(f"min_entropy must be finite, got {value}")

    def _bound(self, override: float | Tensor | None, like: Tensor) -> Tensor | float:
        if override is not None:
            return override
        if torch.compiler.is_compiling():  # keep the bound a graph input, not a constant
            return self._min_entropy.to(like.dtype)
        bound = self.min_entropy
        return bound.to(like.dtype) if isinstance(bound, Tensor) else bound

    def _feasible_bound(self, override: float | Tensor | None) -> float | Tensor:
        return self.min_entropy if override is None else override


class GaussianEntropyProjection(_BoundMixin):
    r"""Entropy bound $\mathcal H(\pi) \ge c$ (Prop. 2) or $= c$ (Prop. 1).

    ``forward(lam) -> std`` for diagonal Gaussians (``lam [..., d]``, the unconstrained log-stds),
    or ``forward(tril_param) -> scale_tril`` with ``diagonal=False`` (only the Cholesky diagonal
    is altered). See [`entropy_projection()`][projection_layers.functional.entropy_projection].

    Args:
        min_entropy: the bound c (float, or a tensor broadcasting with the batch dimensions).
        equality: Prop. 1 (entropy exactly c) if True, else Prop. 2 (at least c).
        diagonal: the parameterisation: ``lam [..., d] -> std`` (True) or
            ``tril_param [..., d, d] -> scale_tril`` (False).

    Raises:
        ValueError: in ``forward``, for a non-finite bound, or where a projected log-std lies
            outside the range whose ``exp`` is a positive finite number of the dtype
            ([-87.3, 88.7] in float32; see the domain in the guide).

    Examples:
        >>> proj = GaussianEntropyProjection(min_entropy=0.0)
        >>> std = proj(torch.full((4, 3), -5.0))   # entropy raised to 0 for each of 4 rows
    """

    def __init__(
        self, min_entropy: float | Tensor, equality: bool = False, diagonal: bool = True
    ) -> None:
        super().__init__()
        self._check_bound(min_entropy)
        self._init_bound(min_entropy)
        self.equality = bool(equality)
        self.diagonal = bool(diagonal)

    def forward(self, param: Tensor, min_entropy: float | Tensor | None = None) -> Tensor:
        """Project ``param``; ``min_entropy`` overrides the stored bound for this call."""
        bound = self._bound(min_entropy, param)
        if self.diagonal:
            return entropy_projection_diag(param, bound, self.equality)
        return entropy_projection(param, bound, self.equality)

    def feasible(
        self,
        scale: Tensor,
        min_entropy: float | Tensor | None = None,
        atol: float | None = None,
    ) -> Tensor:
        """Whether the Gaussian with std (or ``scale_tril`` with ``diagonal=False``) ``scale``
        satisfies this layer's bound up to rounding, per batch element (a bool tensor ``[...]``);
        see [`entropy_feasible()`][projection_layers.functional.entropy_feasible]."""
        bound = self._feasible_bound(min_entropy)
        return entropy_feasible(scale, bound, self.equality, self.diagonal, atol)

    def extra_repr(self) -> str:
        return f"min_entropy={self.min_entropy}, equality={self.equality}, diagonal={self.diagonal}"


class _SoftmaxMethodMixin(_BoundMixin):
    """Holds a checked entry of the soft-max `METHODS` registry (checked once, at construction)
    and the per-step form every projected distribution calls."""

    method: str
    exact: bool

    def _init_method(self, method: str, exact: bool, factors: int) -> None:
        self._spec = softmax_method(method, exact, factors)
        self.method = method
        self.exact = bool(exact)

    @property
    def _fn(self) -> Projection:
        return self._spec.exact if self.exact else self._spec.project

    @property
    def weight_name(self) -> str:
        """What the per-row weight of `projected()` is (``"inverse_temperature"`` of the
        tempered soft-max, ``"mixture_weight"`` of the mixture)."""
        return self._spec.weight

    def _method_repr(self) -> str:
        return f", method={self.method!r}" + (", exact=True" if self.exact else "")


class SoftmaxEntropyProjection(_SoftmaxMethodMixin):
    r"""Entropy bound $\mathcal H(\pi(\cdot|s)) \ge \beta$ for soft-max policies (Eq. 7).

    ``forward(logits [..., n]) -> log_probs [..., n]``, equal to ``log_softmax(logits)`` where the
    bound already holds. Masked actions (logit ``-inf``) keep probability 0 and the bound holds
    over the allowed ones. See
    [`softmax_entropy_projection()`][projection_layers.functional.softmax_entropy_projection].

    Args:
        min_entropy: $\beta \le \log n$ (checked on each call, when n and the masked actions are
            known).
        exact: ``method="mixture"`` only: land on $\mathcal H = \beta$ where the bound is
            active (the mixture weight from a few Newton steps) instead of the closed form of
            Sec. 6, which lands inside.
        method: a key of [`METHODS`][projection_layers.softmax.METHODS]: ``"tempered"`` (the
            default), $\operatorname{softmax}(s z)$ with one $s \in (0, 1]$ per state, the KL
            projection onto the bound (on the bound, invariant to the logits' scale; see
            [`tempered`][projection_layers.tempered]), or ``"mixture"``, the paper's mixture
            with the uniform distribution (Sec. 6).
        sizes: the category counts of independent factors whose logits lie side by side (a
            ``MultiDiscrete`` action; methods defined for products only); the bound is on their
            total entropy.

    Raises:
        ValueError: for a bound that is not finite, an unknown method, or an option the method
            does not have.

    Examples:
        >>> proj = SoftmaxEntropyProjection(min_entropy=0.5)
        >>> log_p = proj(torch.tensor([[10.0, 0.0, 0.0]]))
        >>> dist = torch.distributions.Categorical(logits=log_p)
    """

    def __init__(
        self,
        min_entropy: float | Tensor,
        exact: bool = False,
        method: str = DEFAULT_METHOD,
        sizes: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        self._check_bound(min_entropy)
        self.sizes = None if sizes is None else check_sizes(sizes, sum(int(k) for k in sizes))
        self._init_method(method, exact, 1 if self.sizes is None else len(self.sizes))
        self._init_bound(min_entropy)

    def _sizes(self, logits: Tensor) -> tuple[int, ...]:
        return check_sizes(self.sizes, logits.shape[-1])

    def forward(self, logits: Tensor, min_entropy: float | Tensor | None = None) -> Tensor:
        """Project ``logits``; ``min_entropy`` overrides the stored bound for this call."""
        bound = self._bound(min_entropy, logits)
        return project(self._fn, logits, bound, self._sizes(logits))[0]

    def projected(self, logits: Tensor, min_entropy: float | None = None) -> tuple[Tensor, Tensor]:
        r"""The per-step form for a policy: ``(logits, weight)``, the input itself (the same
        tensor) and a weight of 1 per row where the bound holds in every row, else
        ``(forward(logits), weight)`` with the method's `weight_name` per row.

        One cheap test of the bound without a graph; the same values and first and second
        derivatives as ``forward``. Not for ``torch.compile`` (the test reads the data).
        """
        beta = self.min_entropy if min_entropy is None else min_entropy
        return softmax_projected(self._fn, logits, beta, self._sizes(logits))

    def feasible(
        self,
        log_probs: Tensor,
        min_entropy: float | Tensor | None = None,
        atol: float | None = None,
    ) -> Tensor:
        """Whether each row of ``log_probs`` (or logits) ``[..., n]`` has (total) entropy at least
        the bound, up to rounding (a bool tensor ``[...]``)."""
        bound = self._feasible_bound(min_entropy)
        return softmax_entropy_feasible(log_probs, bound, atol, self.sizes)

    def extra_repr(self) -> str:
        extra = self._method_repr()
        extra += f", sizes={list(self.sizes)}" if self.sizes is not None else ""
        return f"min_entropy={self.min_entropy}{extra}"


class BernoulliEntropyProjection(_SoftmaxMethodMixin):
    r"""Entropy bound on independent Bernoulli factors (a ``MultiBinary`` action): their total
    entropy is $\ge \beta$ in every state.

    ``forward(logits [..., n]) -> logits [..., n]``: each bit is the two-category soft-max of
    $(0, x_k)$, projected by a soft-max method defined for products; the tempered one (the
    default, the only one so far) gives $s x$ with one $s \in (0, 1]$ per state, the KL
    projection onto the bound (on the bound where it is active, ``logits`` unchanged where it
    holds). A bit with logit $\pm\infty$ (masked) stays certain. See
    [`tempered_bernoulli_projection()`][projection_layers.tempered.tempered_bernoulli_projection].

    Args:
        min_entropy: $\beta \le n\log 2$.
        method: a key of [`METHODS`][projection_layers.softmax.METHODS] defined for products.
        exact: for a method with an exact variant.

    Raises:
        ValueError: for a bound that is not finite or a method not defined for products.
    """

    def __init__(
        self, min_entropy: float | Tensor, method: str = DEFAULT_METHOD, exact: bool = False
    ) -> None:
        super().__init__()
        self._check_bound(min_entropy)
        self._init_method(method, exact, factors=2)  # a product of Bernoulli factors
        self._init_bound(min_entropy)

    def forward(self, logits: Tensor, min_entropy: float | Tensor | None = None) -> Tensor:
        """Project Bernoulli ``logits``; ``min_entropy`` overrides the stored bound."""
        return bernoulli_projection(self._fn, logits, self._bound(min_entropy, logits))[0]

    def projected(self, logits: Tensor, min_entropy: float | None = None) -> tuple[Tensor, Tensor]:
        """The per-step form for a policy, as `SoftmaxEntropyProjection.projected()`."""
        beta = self.min_entropy if min_entropy is None else min_entropy
        return bernoulli_projected(self._fn, logits, beta)

    def feasible(
        self,
        logits: Tensor,
        min_entropy: float | Tensor | None = None,
        atol: float | None = None,
    ) -> Tensor:
        """Whether the Bernoulli factors with ``logits [..., n]`` have total entropy at least the
        bound, up to rounding (a bool tensor ``[...]``)."""
        entropy = bernoulli_entropy(logits)
        bound = as_bound(self._feasible_bound(min_entropy), entropy)
        return entropy >= bound - rounding_slack(entropy, bound, atol)

    def extra_repr(self) -> str:
        return f"min_entropy={self.min_entropy}{self._method_repr()}"


class _TrustRegion(nn.Module):
    eps: float
    beta: float | None = None

    def inverse(self, q_mean: Tensor, q_scale_tril: Tensor) -> tuple[Tensor, Tensor]:
        """Parameters ``(mean_param, tril_param)`` that this layer maps back to q exactly."""
        return entropy_kl_inverse(q_mean, q_scale_tril)

    def feasible(
        self,
        mean: Tensor,
        scale_tril: Tensor,
        q_mean: Tensor,
        q_scale_tril: Tensor,
        atol: float | None = None,
    ) -> Tensor:
        """Whether ``N(mean, scale_tril)`` (or ``(mean, std)`` for a diagonal q) satisfies this
        layer's bounds against q, up to rounding, per batch element (a bool tensor); see
        [`kl_feasible()`][projection_layers.functional.kl_feasible]."""
        return kl_feasible(mean, scale_tril, q_mean, q_scale_tril, self.eps, self.beta, atol)


class GaussianKLProjection(_TrustRegion):
    r"""KL trust region $\mathrm{KL}(\pi\|q) \le \epsilon$ without an entropy bound.

    ``forward(mean_param, tril_param, q_mean, q_scale_tril) -> (mean, scale_tril)`` (or
    ``(mean, std)`` when ``q_scale_tril`` is q's std). See
    [`kl_projection()`][projection_layers.functional.kl_projection].

    Args:
        eps: the KL bound, > 0.
        exact: land on $\mathrm{KL} = \epsilon$ whenever the bound is active (see
            [`kl`][projection_layers.kl]).

    Raises:
        ValueError: in ``forward``, for input outside the domain stated in
            [`kl`][projection_layers.kl] (a ``q_scale_tril`` that is not lower-triangular or
            too ill-conditioned for the dtype, among others).
    """

    def __init__(self, eps: float, exact: bool = False) -> None:
        super().__init__()
        check_positive("eps", eps)
        self.eps = float(eps)
        self.exact = bool(exact)

    def forward(
        self, mean_param: Tensor, tril_param: Tensor, q_mean: Tensor, q_scale_tril: Tensor
    ) -> tuple[Tensor, Tensor]:
        return kl_projection(mean_param, tril_param, q_mean, q_scale_tril, self.eps, self.exact)

    def extra_repr(self) -> str:
        return f"eps={self.eps}" + (", exact=True" if self.exact else "")


class GaussianEntropyKLProjection(_TrustRegion):
    r"""The projection of Sec. 3: $\mathrm{KL}(\pi\|q)\le\epsilon$ and
    $\mathcal H(q)-\mathcal H(\pi)\le\beta$ (Eqs. 2-3) for every batch element.

    ``forward(mean_param, tril_param, q_mean, q_scale_tril) -> (mean, scale_tril)``; with a
    diagonal q (``q_scale_tril`` = q's std ``[..., d]``, ``tril_param`` = lambda ``[..., d]``) it
    returns ``(mean, std)``. ``inverse(q_mean, q_scale_tril)`` gives the parameters that map to q
    (the start of each update). Gradient ascent on ``L(proj(params))`` is then unconstrained.
    See [`entropy_kl_projection()`][projection_layers.functional.entropy_kl_projection] for the
    math.

    Args:
        eps: the KL bound, > 0.
        beta: the entropy-loss bound, ``0 <= beta < eps``: the paper's covariance step is
            defined only there. (The entropy bound is not superfluous for beta >= eps: the KL
            ball allows larger entropy losses; `rl.PPOProj` follows the entropy step with the
            KL-only `kl_projection` in that case.)
        exact: land on $\mathrm{KL} = \epsilon$ whenever the KL bound is active, where the
            closed form of Sec. 3 can land inside (see [`kl`][projection_layers.kl]).

    Raises:
        ValueError: in ``forward``, as
            [`GaussianKLProjection`][projection_layers.GaussianKLProjection].

    Examples:
        >>> proj = GaussianEntropyKLProjection(eps=0.1, beta=0.05)
        >>> mean_p, tril_p = proj.inverse(q_mean, q_scale_tril)
        >>> mean_p.requires_grad_(); tril_p.requires_grad_()
        >>> mean, scale_tril = proj(mean_p, tril_p, q_mean, q_scale_tril)
    """

    def __init__(self, eps: float, beta: float, exact: bool = False) -> None:
        super().__init__()
        check_eps_beta(eps, beta)
        self.eps = float(eps)
        self.beta = float(beta)
        self.exact = bool(exact)

    def forward(
        self, mean_param: Tensor, tril_param: Tensor, q_mean: Tensor, q_scale_tril: Tensor
    ) -> tuple[Tensor, Tensor]:
        return entropy_kl_projection(
            mean_param, tril_param, q_mean, q_scale_tril, self.eps, self.beta, self.exact
        )

    def extra_repr(self) -> str:
        return f"eps={self.eps}, beta={self.beta}" + (", exact=True" if self.exact else "")


__all__ = [
    "BernoulliEntropyProjection",
    "GaussianEntropyKLProjection",
    "GaussianEntropyProjection",
    "GaussianKLProjection",
    "SoftmaxEntropyProjection",
]
