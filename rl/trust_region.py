r"""Per-state trust regions of [`PPOProj`][rl.ppo_proj.PPOProj]: one family per action distribution.

A family reads the parameters of an SB3 distribution (the torch distribution that its
``proba_distribution`` built), and computes on those parameters, state by state: the KL divergence
$\mathrm{KL}(\pi(\cdot|s)\|q(\cdot|s))$, the entropy, the log-probability of actions, and the
projection onto

$$
\mathrm{KL}(\pi(\cdot|s)\,\|\,q(\cdot|s)) \le \epsilon, \qquad \mathcal H(\pi(\cdot|s)) \ge \beta
\qquad (2, 7)
$$

for every state s, where q is the rollout policy and $\beta$ the absolute entropy bound of Eq. 7.

* `GaussianFamily` (``Box``: SB3's diagonal Gaussian, gSDE's per-state std, or a
  ``MultivariateNormal`` with a Cholesky factor): the paper's Sec. 3 projection
  ([`entropy_kl_projection()`][projection_layers.functional.entropy_kl_projection]) with the
  relative bound $\beta_s = \mathcal H(q_s) - \beta$ (see `gaussian_trust_region()`).
* `SoftmaxFamily` (``Discrete``, ``MultiDiscrete``, ``MultiBinary``; a Bernoulli bit is a
  two-category factor): the categorical KL + entropy projection
  ([`SoftmaxEntropyKLProjection`][projection_layers.softmax_kl.SoftmaxEntropyKLProjection]) on
  the factors' log-probabilities side by side, with the KL and the entropy of the whole product.

Parameters are tuples of tensors with a leading batch dimension, so that the trainer can index,
detach and concatenate them without knowing the family.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch as th
import torch.nn.functional as F
from stable_baselines3.common import distributions as sb3
from stable_baselines3.common.distributions import Distribution
from torch import Tensor
from torch.distributions import MultivariateNormal, Normal

from projection_layers import SoftmaxEntropyKLProjection
from projection_layers.functional import (
    LOG_2PI,
    entropy_kl_projection,
    entropy_loss_shift,
    entropy_shift,
    gaussian_entropy,
    gaussian_entropy_diag,
    gaussian_entropy_log_std,
    gaussian_kl,
    gaussian_log_prob,
    kl_projection,
    kl_step_diag,
)
from projection_layers.gaussian import cov_parts_log_std, mean_part_log_std
from projection_layers.validation import as_bound, check_cholesky_diagonal, check_last_dim

__all__ = [
    "GaussianFamily",
    "Params",
    "SoftmaxFamily",
    "TrustRegionFamily",
    "family_of",
    "gaussian_trust_region",
]

Params = tuple[Tensor, ...]
"""A distribution's parameters, each ``[batch, ...]``."""


def index_params(params: Params, index: Tensor | slice) -> Params:
    """The rows ``index`` of every parameter tensor."""
    return tuple(p[index] for p in params)


def detach_params(params: Params) -> Params:
    """The parameters without their graph."""
    return tuple(p.detach() for p in params)


class TrustRegionFamily:
    """What `PPOProj` needs of a distribution family, on parameter tuples (see the module)."""

    def params(self, dist: Distribution) -> Params:
        """The parameters of the torch distribution that ``dist`` holds (with their graph)."""
        raise NotImplementedError

    def kl(self, p: Params, q: Params) -> Tensor:
        r"""$\mathrm{KL}(p\|q)$ per state, ``[batch]``."""
        raise NotImplementedError

    def entropy(self, p: Params) -> Tensor:
        """The entropy per state, ``[batch]``."""
        raise NotImplementedError

    def log_prob(self, p: Params, actions: Tensor) -> Tensor:
        """The log-probability of ``actions`` (as SB3's rollout buffer stores them), ``[batch]``."""
        raise NotImplementedError

    def outside(self, p: Params, q: Params, eps: float) -> Tensor:
        r"""Where $\mathrm{KL}(p\|q) > \epsilon$ (the projection is active), ``[batch]`` bool."""
        return self.kl(p, q) > eps

    def project(self, p: Params, q: Params, eps: float, min_entropy: float, exact: bool) -> Params:
        r"""The projection of p onto $\mathrm{KL}(\cdot\|q) \le \epsilon$,
        $\mathcal H \ge$ ``min_entropy``, per state (differentiable in p)."""
        raise NotImplementedError

    def prepare(self, q: Params, eps: float, min_entropy: float) -> Params:
        """q with what `project_prepared` needs of it alone, row by row (so that the rows of a
        minibatch are `index_params` of it): computed once for the many projections onto the
        same q. Its leading entries are q's own, for `kl`, `outside` and the like."""
        return q

    def project_prepared(
        self, p: Params, prepared: Params, eps: float, min_entropy: float, exact: bool
    ) -> Params:
        """`project` onto the q of ``prepared`` (rows of `prepare`'s result), the same values."""
        return self.project(p, prepared, eps, min_entropy, exact)


def gaussian_trust_region(
    mean: Tensor,
    scale: Tensor,
    q_mean: Tensor,
    q_scale: Tensor,
    eps: float,
    min_entropy: float,
    exact: bool = False,
) -> tuple[Tensor, Tensor]:
    r"""Project Gaussians onto $\mathrm{KL}(\pi_s\|q_s) \le \epsilon$ and
    $\mathcal H(\pi_s) \ge \beta$ (absolute), state by state.

    The layer of Sec. 3 bounds the entropy relative to q, $\mathcal H(q) - \mathcal H(\pi) \le
    \beta_s$ (Eq. 3). The absolute bound of Eq. 7 is the same set with
    $\beta_s = \mathcal H(q_s) - \beta$, state by state; $\beta_s \ge 0$ when q satisfies the
    bound (the rollout policy does, up to rounding; it is clamped at 0). The paper's covariance
    step $\eta_2 = (\epsilon - \max(e, 0))/(m + r)$ needs $\beta_s < \epsilon$. Where
    $\beta_s \ge \epsilon$ (q's entropy is far above the bound) the entropy bound is not
    superfluous (a KL of $\epsilon$ can lose up to about $\sqrt{2d\epsilon}$ nats of entropy), so
    those states get the entropy step (Prop. 2) followed by the KL step with
    $\eta_2 = \epsilon/\mathrm{KL}$
    ([`kl_projection()`][projection_layers.functional.kl_projection]); the interpolation keeps the
    entropy bound because $-\log|\cdot|$ is convex, $\mathcal H(q) - \mathcal H(\pi') \le
    \eta_2(\mathcal H(q) - \mathcal H(\pi)) \le \beta_s$. The set is never empty ($\pi = q$
    satisfies both bounds), so both bounds hold in every state.

    Args:
        mean: means ``[batch, d]``.
        scale: stds ``[batch, d]`` or Cholesky factors ``[batch, d, d]``, whose entropy is
            already at least ``min_entropy`` (the entropy-projected acting policy) or not.
        q_mean: q's means ``[batch, d]``.
        q_scale: q's stds or Cholesky factors, as ``scale``.
        eps: the KL bound $\epsilon > 0$.
        min_entropy: the absolute bound $\beta$ (nats), at most $\mathcal H(q_s)$.
        exact: land on $\mathrm{KL} = \epsilon$ wherever the KL bound is active.

    Returns:
        ``(mean, scale)`` of the projected Gaussians, ``scale`` shaped as the input's.
    """
    diagonal = scale.dim() == mean.dim()
    if diagonal:
        q_entropy = gaussian_entropy_diag(q_scale)
        param = scale.log()
    else:
        q_entropy = gaussian_entropy(q_scale)
        diag = th.diagonal(scale, dim1=-2, dim2=-1)
        param = th.tril(scale, -1) + th.diag_embed(diag.log())
    beta_rel = (q_entropy.detach() - min_entropy).clamp_min(0.0)
    paper = beta_rel < eps
    n_paper = int(paper.sum())
    if n_paper == paper.numel():
        return entropy_kl_projection(mean, param, q_mean, q_scale, eps, beta_rel, exact)
    # entropy step with the absolute bound, then the KL step alone
    ent_param = _entropy_step(param, diagonal, beta_rel, q_scale)
    kl_mean, kl_scale = kl_projection(mean, ent_param, q_mean, q_scale, eps, exact)
    if n_paper == 0:
        return kl_mean, kl_scale
    # rows where beta_s >= eps get beta_s = 0 in the paper's step (valid) and are replaced
    beta_paper = th.where(paper, beta_rel, th.zeros_like(beta_rel))
    out_mean, out_scale = entropy_kl_projection(
        mean, param, q_mean, q_scale, eps, beta_paper, exact
    )
    rows = paper.unsqueeze(-1)
    out_mean = th.where(rows, out_mean, kl_mean)
    out_scale = th.where(rows if diagonal else rows.unsqueeze(-1), out_scale, kl_scale)
    return out_mean, out_scale


def _entropy_step(param: Tensor, diagonal: bool, beta_rel: Tensor, q_scale: Tensor) -> Tensor:
    r"""Prop. 2 for $\mathcal H(q) - \mathcal H(\pi) \le \beta_s$ on the log-diagonal."""
    if diagonal:
        return param + entropy_loss_shift(param, q_scale.log(), beta_rel).unsqueeze(-1)
    lam = th.diagonal(param, dim1=-2, dim2=-1)
    q_log_diag = th.diagonal(q_scale, dim1=-2, dim2=-1).log()
    shifted = lam + entropy_loss_shift(lam, q_log_diag, beta_rel).unsqueeze(-1)
    return th.tril(param, -1) + th.diag_embed(shifted)


class GaussianFamily(TrustRegionFamily):
    """``Box`` actions: ``(mean [batch, d], std [batch, d])`` of a ``Normal`` (SB3's diagonal
    Gaussian and gSDE) or ``(mean, scale_tril [batch, d, d])`` of a ``MultivariateNormal``."""

    def params(self, dist: Distribution) -> Params:
        inner = dist.distribution
        if isinstance(inner, Normal):
            return inner.loc, inner.scale
        if isinstance(inner, MultivariateNormal):
            return inner.loc, inner.scale_tril
        raise ValueError(
            f"PPOProj's Gaussian trust region needs a Normal or MultivariateNormal, got "
            f"{type(inner).__name__}"
        )

    def kl(self, p: Params, q: Params) -> Tensor:
        if p[1].dim() == p[0].dim():
            # gaussian_kl_diag's parts, summed as they come (the same values, without its
            # broadcast_shapes and expands, which cost more than the arithmetic here)
            q_log_std = q[1].log()
            mean_part = mean_part_log_std(p[0], q[0], q_log_std).to(p[0].dtype)
            r, e = cov_parts_log_std(p[1].log(), q_log_std)
            return mean_part + r + e
        return gaussian_kl(p[0], p[1], q[0], q[1])

    def entropy(self, p: Params) -> Tensor:
        if p[1].dim() == p[0].dim():
            return gaussian_entropy_diag(p[1])
        return gaussian_entropy(p[1])

    def log_prob(self, p: Params, actions: Tensor) -> Tensor:
        mean, scale = p
        if scale.dim() == mean.dim():
            z = (actions - mean) / scale
            return (-0.5 * z.square() - scale.log()).sum(-1) - 0.5 * mean.shape[-1] * LOG_2PI
        return gaussian_log_prob(actions.unsqueeze(-2), mean, scale).squeeze(-1)

    def outside(self, p: Params, q: Params, eps: float) -> Tensor:
        if p[1].dim() != p[0].dim():
            return self.kl(p, q) > eps
        # the diagonal KL in few operations: this test runs on every minibatch
        ratio = p[1] / q[1]
        z = (p[0] - q[0]) / q[1]
        return 0.5 * (ratio.square() + z.square() - 1.0).sum(-1) - ratio.log().sum(-1) > eps

    def project(self, p: Params, q: Params, eps: float, min_entropy: float, exact: bool) -> Params:
        return gaussian_trust_region(p[0], p[1], q[0], q[1], eps, min_entropy, exact)

    def prepare(self, q: Params, eps: float, min_entropy: float) -> Params:
        """For diagonal Gaussians: ``(mean, std, log std, beta_s < eps, H(q) - beta_s)`` of q
        (the rows that take the paper's step, and the entropy step's target), with the checks
        of `gaussian_trust_region()`'s layers on q's std done once here; other q as is."""
        mean, std = q[:2]
        if std.dim() != mean.dim():
            return q
        check_cholesky_diagonal("q_scale_tril (q's std)", std)
        beta_rel = (gaussian_entropy_diag(std).detach() - min_entropy).clamp_min(0.0)
        log_std = std.log()
        target = gaussian_entropy_log_std(log_std) - beta_rel
        return mean, std, log_std, beta_rel < eps, target

    def project_prepared(
        self, p: Params, prepared: Params, eps: float, min_entropy: float, exact: bool
    ) -> Params:
        r"""`gaussian_trust_region()` with q's parts from `prepare` (the layers' diagonal path,
        without re-deriving and re-checking them per minibatch); full covariances take
        `project`. Branch-free (no host sync), so that it compiles into one graph: every row
        takes the entropy step (Prop. 2 for $\mathcal H(q) - \mathcal H(\pi) \le \beta_s$),
        then the KL step with the paper's $\eta_2$ where $\beta_s < \epsilon$ and
        $\eta_2 = \epsilon/\mathrm{KL}$ elsewhere, row by row, as `gaussian_trust_region()`
        does."""
        if len(prepared) == 2:
            return self.project(p, prepared, eps, min_entropy, exact)
        q_mean, _, q_log_std, paper, target = prepared
        mean, param = p[0], p[1].log()
        check_last_dim("mean_param", mean, q_mean.shape[-1])
        check_last_dim("tril_param", param, q_mean.shape[-1], trailing=1)
        log_std = param + entropy_shift(param, target).unsqueeze(-1)
        return kl_step_diag(mean, log_std, q_mean, q_log_std, as_bound(eps, q_mean), paper, exact)


class SoftmaxFamily(TrustRegionFamily):
    """``Discrete``, ``MultiDiscrete`` and ``MultiBinary``: the factors' log-probabilities side
    by side, ``(log_probs [batch, sum(sizes)],)``; a bit of ``MultiBinary`` is a factor of two
    categories (0, 1).

    Args:
        sizes: the categories of each factor.
        bernoulli: the distribution is SB3's ``BernoulliDistribution`` (logits per bit).
    """

    def __init__(self, sizes: Sequence[int], bernoulli: bool = False) -> None:
        self.sizes = tuple(int(k) for k in sizes)
        self.bernoulli = bool(bernoulli)
        offsets = [0]
        for k in self.sizes[:-1]:
            offsets.append(offsets[-1] + k)
        self._offsets = th.tensor(offsets, dtype=th.long)
        self._layer: th.nn.Module | None = None

    def params(self, dist: Distribution) -> Params:
        inner = dist.distribution
        if self.bernoulli:
            x = inner.logits
            # log P(bit = 0), log P(bit = 1) side by side per bit
            return (th.stack([F.logsigmoid(-x), F.logsigmoid(x)], dim=-1).flatten(-2),)
        if isinstance(inner, list):
            return (th.cat([d.logits for d in inner], dim=-1),)
        return (inner.logits,)

    def _factors(self, log_probs: Tensor) -> list[Tensor]:
        if len(self.sizes) == 1:
            return [log_probs]
        return list(th.split(log_probs, list(self.sizes), dim=-1))

    def kl(self, p: Params, q: Params) -> Tensor:
        lp, lq = p[0], q[0]
        prob = lp.exp()
        terms = th.where(prob > 0, prob * (lp - lq), th.zeros_like(prob))
        return terms.sum(-1)

    def entropy(self, p: Params) -> Tensor:
        lp = p[0]
        prob = lp.exp()
        return -th.where(prob > 0, prob * lp, th.zeros_like(prob)).sum(-1)

    def log_prob(self, p: Params, actions: Tensor) -> Tensor:
        lp = p[0]
        index = actions.long().reshape(lp.shape[0], -1) + self._offsets.to(lp.device)
        return lp.gather(-1, index).sum(-1)

    def project(self, p: Params, q: Params, eps: float, min_entropy: float, exact: bool) -> Params:
        if self._layer is None or self._layer.exact != exact:
            sizes = self.sizes if len(self.sizes) > 1 else None
            self._layer = SoftmaxEntropyKLProjection(eps, min_entropy, sizes=sizes, exact=exact)
        return (self._layer(p[0], q[0], eps=eps, min_entropy=min_entropy),)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_layer"] = None
        return state


def family_of(dist: Distribution) -> TrustRegionFamily:
    """The trust-region family of an SB3 distribution (projected or not).

    Raises:
        ValueError: for a distribution that is neither Gaussian nor categorical/Bernoulli.
    """
    if isinstance(dist, sb3.CategoricalDistribution):
        return SoftmaxFamily([int(dist.action_dim)])
    if isinstance(dist, sb3.MultiCategoricalDistribution):
        return SoftmaxFamily([int(n) for n in dist.action_dims])
    if isinstance(dist, sb3.BernoulliDistribution):
        return SoftmaxFamily([2] * int(dist.action_dims), bernoulli=True)
    if isinstance(dist, sb3.DiagGaussianDistribution | sb3.StateDependentNoiseDistribution):
        return GaussianFamily()
    if isinstance(getattr(dist, "distribution", None), Normal | MultivariateNormal):
        return GaussianFamily()  # a custom distribution that has built a Gaussian
    raise ValueError(
        "PPOProj supports Gaussian (Normal or MultivariateNormal), categorical and Bernoulli "
        f"action distributions, got {type(dist).__name__}"
    )
