r"""Stable-Baselines3 action distributions with a hard entropy bound (Sec. 6, Eq. 7).

Each class below is the SB3 distribution that ``make_proba_distribution`` builds for an action
space, with the same constructor arguments, network head (``proba_distribution_net``) and
``proba_distribution`` signature. Its ``proba_distribution`` passes the parameters through a
projection layer of `projection_layers` first, so that the distribution it builds satisfies

$$
\mathcal H(\pi(\cdot|s)) \ge \beta \quad \text{for every state } s \qquad (7)
$$

where $\mathcal H$ is the entropy of the whole action distribution (the sum of the factors'
entropies for a product), and it is the identity in every state where the bound already holds.
Whatever builds the distribution (SB3's ``_get_action_dist_from_latent`` or a custom policy's
override of it) gets the bound, as long as it calls ``self.action_dist.proba_distribution``.

| action space | SB3 distribution | projection |
|---|---|---|
| ``Box`` | ``DiagGaussian...`` | Prop. 2 on the log-std, $\log\sigma_i + \max(0, -h)/d$ (Eq. 5) |
| ``Box``, ``use_sde=True`` | ``StateDependentNoise...`` | Prop. 2 per state on gSDE's std |
| ``Discrete`` | ``Categorical...`` | the tempered soft-max, or the mixture of Sec. 6 |
| ``MultiDiscrete`` | ``MultiCategorical...`` | tempered, one temperature for all factors |
| ``MultiBinary`` | ``Bernoulli...`` | tempered Bernoulli logits, one temperature |

(``...`` is ``Distribution``; the projected classes are ``Projected`` + the SB3 name.)

The bound $\beta$ lives in the projection layer's float64 buffer. The policy owns the layer as
its submodule ``action_projection`` (so the bound is saved, loaded and moved with it) and the
distribution holds a reference to it as `ProjectedDistribution.projection`. Every
``proba_distribution`` call builds fresh ``torch.distributions`` objects (TRPO keeps a shallow
copy of the old one), and each projection is twice differentiable (TRPO's Fisher-vector
products).

**gSDE.** SB3's state-dependent exploration acts with $a = \mu(s) + z(s)^T W$,
$W_{ij} \sim \mathcal N(0, \sigma_{ij}^2)$ drawn once per ``reset_noise``, and scores actions with
$\mathcal N(\mu(s), v(s) + \epsilon)$, $v_j(s) = \sum_i z_i(s)^2\sigma_{ij}^2$. The projection
applies Prop. 2 to $\tfrac12\log(v(s) + \epsilon)$ row by row, which multiplies the std of state s
by $c(s) = \exp(\max(0, -h_s)/d) \ge 1$; where $c(s) > 1$ the noise becomes
$c(s)\,(z(s)^T W + \sqrt\epsilon\,\xi)$, $\xi \sim \mathcal N(0, I)$, whose variance
$c(s)^2(v(s) + \epsilon)$ is exactly that of the projected distribution, so the actions taken
follow the distribution whose entropy is bounded. Where the bound holds, sampling is SB3's own.

**Not covered.** ``squash_output=True`` (gSDE followed by tanh): the entropy of
$\tanh(X)$, $X \sim \mathcal N(\mu, \sigma^2)$, is $\mathcal H(X) + \mathbb E[\log(1 -
\tanh^2 X)]$; it has no closed form, it tends to $-\infty$ as $\sigma \to \infty$ (the mass piles
up at $\pm 1$) as well as when $\sigma \to 0$, and its maximum over $\sigma$ falls without bound as
$|\mu|$ grows. So no projection of the std alone can guarantee $\mathcal H \ge \beta$, and
`projected_distribution()` raises.
"""

from __future__ import annotations

import math

import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import (
    BernoulliDistribution,
    CategoricalDistribution,
    DiagGaussianDistribution,
    Distribution,
    MultiCategoricalDistribution,
    StateDependentNoiseDistribution,
)
from torch import nn
from torch.distributions import Bernoulli, Categorical, Normal

from projection_layers import (
    BernoulliEntropyProjection,
    GaussianEntropyProjection,
    SoftmaxEntropyProjection,
)
from projection_layers.functional import (
    DEFAULT_METHOD,
    bernoulli_entropy,
    gaussian_entropy_log_std,
    softmax_entropy,
)

__all__ = [
    "ProjectedBernoulliDistribution",
    "ProjectedCategoricalDistribution",
    "ProjectedDiagGaussianDistribution",
    "ProjectedDistribution",
    "ProjectedMultiCategoricalDistribution",
    "ProjectedStateDependentNoiseDistribution",
    "max_bound",
    "max_entropy",
    "max_log_std",
    "projected_distribution",
]


def max_entropy(action_space: spaces.Space) -> float:
    r"""The largest entropy of a distribution on ``action_space``, the upper end of the bounds
    $\beta$ it admits.

    Args:
        action_space: ``Discrete(n)`` ($\log n$), ``MultiDiscrete(nvec)`` ($\sum_g \log n_g$),
            ``MultiBinary(n)`` ($n\log 2$) or ``Box`` ($+\infty$).

    Returns:
        The maximum, in nats.

    Raises:
        ValueError: for any other space.
    """
    if isinstance(action_space, spaces.Discrete):
        return math.log(int(action_space.n))
    if isinstance(action_space, spaces.MultiDiscrete):
        return float(sum(math.log(int(n)) for n in action_space.nvec.flatten()))
    if isinstance(action_space, spaces.MultiBinary):
        return int(math.prod(action_space.shape)) * math.log(2.0)
    if isinstance(action_space, spaces.Box):
        return math.inf
    raise ValueError(
        "action_space must be Box, Discrete, MultiDiscrete or MultiBinary, got "
        f"{type(action_space).__name__}"
    )


def max_log_std(dtype: th.dtype = th.float32) -> float:
    r"""The largest log-std a Gaussian policy can use in ``dtype``:
    $L = \tfrac12\log(\text{finfo.max}) - \log 10$ (42.06 in float32, 352.6 in float64).

    ``torch.distributions.Normal`` squares both the std and the deviation of an action from the
    mean in ``log_prob``; with $\sigma \le e^L$ both stay finite for every action within
    $10\sigma$ of the mean (any other has probability below $10^{-22}$).

    Args:
        dtype: a floating-point dtype (the policy's).

    Returns:
        $L$, in nats.
    """
    return 0.5 * math.log(th.finfo(dtype).max) - math.log(10.0)


def max_bound(action_space: spaces.Space, dtype: th.dtype = th.float32) -> float:
    r"""The largest bound $\beta$ a policy on ``action_space`` can keep in ``dtype``.

    `max_entropy()` for ``Discrete``, ``MultiDiscrete`` and ``MultiBinary``; for a ``Box`` of
    $d$ dimensions, the entropy of the Gaussian whose every std is $e^L$ (`max_log_std()`),
    $\tfrac d2\log(2\pi e) + dL$ (43.48 for $d = 1$ in float32): the entropy of a diagonal
    Gaussian is $\tfrac d2\log(2\pi e) + \sum_i\log\sigma_i$, so a larger bound needs some
    $\sigma_i > e^L$, whose variance or actions overflow.

    Args:
        action_space: a ``Box``, ``Discrete``, ``MultiDiscrete`` or ``MultiBinary`` space.
        dtype: the policy's floating-point dtype.

    Returns:
        The largest bound, in nats.

    Raises:
        ValueError: for any other space.
    """
    if isinstance(action_space, spaces.Box):
        d = int(math.prod(action_space.shape))
        return d * (0.5 * math.log(2.0 * math.pi * math.e) + max_log_std(dtype))
    return max_entropy(action_space)


class ProjectedDistribution:
    """What every projected distribution adds to its SB3 base: the projection layer holding the
    bound, and per-state statistics of the last distribution built.

    Attributes:
        projection: the layer whose float64 buffer holds $\\beta$ (the policy's
            ``action_projection``, which saves and moves it).
    """

    projection: nn.Module

    @property
    def min_entropy(self) -> float:
        r"""The bound $\beta$ in force (nats)."""
        return float(self.projection.min_entropy)

    def unprojected_entropy(self) -> th.Tensor:
        """The entropy, per state ``[batch]``, of the distribution the parameters of the last
        ``proba_distribution`` call give without the projection."""
        raise NotImplementedError

    def _diagnostics(self) -> dict[str, th.Tensor]:
        return {}

    def entropy_stats(self) -> dict[str, th.Tensor]:
        r"""Per-state entropies of the last distribution built, before and after the projection.

        Returns:
            ``entropy`` (projected), ``entropy_unprojected`` and ``active`` (bool: the unprojected
            entropy is below the bound, so the projection changed the distribution), each
            ``[batch]``; soft-max and Bernoulli distributions add how far the projection moved:
            ``inverse_temperature`` $s$ of the tempered projection or ``mixture_weight``
            $\alpha$ of the mixture (1 where inactive), and, for ``Discrete``, ``logit_spread``
            (largest minus smallest unprojected logit).
        """
        with th.no_grad():
            raw = self.unprojected_entropy()
            projected = self.entropy()  # type: ignore[attr-defined]
            # compared in float64, as the bound test of proba_distribution
            active = raw.double() < self.min_entropy
            return {
                "entropy": projected,
                "entropy_unprojected": raw,
                "active": active,
                **self._diagnostics(),
            }


class ProjectedDiagGaussianDistribution(ProjectedDistribution, DiagGaussianDistribution):
    r"""SB3's ``DiagGaussianDistribution(action_dim)`` with the std projected by Prop. 2.

    ``proba_distribution(mean_actions, log_std)`` builds ``Normal(mean_actions, std)`` with
    $\log\sigma_i = \lambda_i + \max(0, -h(\lambda, \beta))/d$ (Eq. 5), so the entropy of the whole
    d-dimensional Gaussian is at least $\beta$, exactly $\beta$ where the bound is active. SB3's
    ``log_std`` $\lambda$ ``[d]`` is one for all states, so the std is computed once per call;
    without a graph (rollouts) it is reused until ``log_std`` or the bound changes. A ``log_std``
    given per state ``[batch, d]`` (a custom policy) is projected row by row.
    """

    projection: GaussianEntropyProjection
    _cached_std: tuple[th.Tensor, float, th.Tensor] | None = None
    """``(log_std, bound, std)`` of the last projection without a graph."""

    def proba_distribution(  # type: ignore[override]
        self, mean_actions: th.Tensor, log_std: th.Tensor
    ) -> ProjectedDiagGaussianDistribution:
        """Build a fresh ``Normal(mean_actions, projected std)``.

        Args:
            mean_actions: means ``[batch, d]``.
            log_std: the unprojected log-std $\\lambda$, ``[d]`` or ``[batch, d]``.

        Returns:
            ``self``, holding the new ``torch.distributions.Normal``.
        """
        if log_std.dim() == 1 and not (log_std.requires_grad and th.is_grad_enabled()):
            std = self._rollout_std(log_std)
        else:
            std = self.projected_std(log_std, self.projection.min_entropy)
        self.log_std_unprojected = log_std
        self.distribution = Normal(mean_actions, std.expand_as(mean_actions))
        return self

    def _rollout_std(self, log_std: th.Tensor) -> th.Tensor:
        # The std is one for all states and changes only with log_std or the bound, so a rollout
        # projects once and then compares log_std's d values per step. It pays end to end: with
        # the bound active in every rollout, learn() on Pendulum takes 0.85x (PPO-Inq) and 0.81x
        # (TRPO-Inq) the CPU time it takes without the cache; 0.89-0.99x where the bound is
        # inactive (medians of 6 alternated runs of 4096 steps, experiments.benchmarks.sb3's
        # time_learn, on a shared 2-core machine).
        beta = self.projection.min_entropy
        cached = self._cached_std
        if not (
            cached is not None
            and cached[1] == beta
            and cached[0].dtype == log_std.dtype
            and cached[0].device == log_std.device
            and th.equal(cached[0], log_std)
        ):
            with th.no_grad():
                std = self.projected_std(log_std, beta)
            cached = self._cached_std = (log_std.detach().clone(), beta, std)
        return cached[2]

    def projected_std(self, log_std: th.Tensor, beta: float) -> th.Tensor:
        r"""The std of ``Normal(mean, std)`` with $\mathcal H \ge$ ``beta`` (Prop. 2) from the
        unprojected log-std ``[d]`` or ``[batch, d]``, differentiable; where the bound holds in
        every row the layer is the identity, so ``exp(log_std)`` is returned (same values and
        derivatives)."""
        raw = gaussian_entropy_log_std(log_std.detach().double())
        if raw.numel() == 0 or raw.min().item() >= beta:
            return log_std.exp()
        return self.projection(log_std, min_entropy=beta)

    def unprojected_entropy(self) -> th.Tensor:
        raw = gaussian_entropy_log_std(self.log_std_unprojected.detach().double())
        return raw.expand(self.distribution.loc.shape[:-1])


class ProjectedStateDependentNoiseDistribution(
    ProjectedDistribution, StateDependentNoiseDistribution
):
    r"""SB3's gSDE distribution with Prop. 2 applied per state (see the module docstring).

    ``proba_distribution(mean_actions, log_std, latent_sde)`` computes SB3's std
    $\sqrt{v(s) + \epsilon}$ and, in the states where its entropy is below $\beta$, raises every
    log-std of the state by $\max(0, -h_s)/d$ (Prop. 2, Eq. 5); ``sample`` scales the exploration
    noise of those states alike. Only ``squash_output=False`` (``bijector is None``).
    """

    projection: GaussianEntropyProjection
    noise_scale: th.Tensor | None = None
    """Projected over SB3's std, ``[batch, d]``, where the bound binds in some state; else None."""

    def proba_distribution(  # type: ignore[override]
        self, mean_actions: th.Tensor, log_std: th.Tensor, latent_sde: th.Tensor
    ) -> ProjectedStateDependentNoiseDistribution:
        """Build a fresh ``Normal`` whose std is SB3's gSDE std projected per state.

        Args:
            mean_actions: means ``[batch, d]``.
            log_std: gSDE's log-std parameter ``[latent_sde_dim, d]`` (or ``[latent_sde_dim, 1]``).
            latent_sde: the latent features ``[batch, latent_sde_dim]``.

        Returns:
            ``self``, holding the new ``torch.distributions.Normal``.
        """
        self._latent_sde = latent_sde if self.learn_features else latent_sde.detach()
        variance = th.mm(self._latent_sde**2, self.get_std(log_std) ** 2)
        std = th.sqrt(variance + self.epsilon)  # SB3's std, exactly
        log_scale = std.log()
        # the bound test in float64, as the policy's float bound
        raw = gaussian_entropy_log_std(log_scale.detach().double())
        beta = self.projection.min_entropy
        self.entropy_unprojected_ = raw
        self.noise_scale = None
        if raw.numel() and raw.min().item() < beta:
            active = (raw < beta).unsqueeze(-1)
            projected = th.where(active, self.projection(log_scale, min_entropy=beta), std)
            self.noise_scale = projected.detach() / std.detach()
            self.noise_active = active
            std = projected
        self.distribution = Normal(mean_actions, std)
        return self

    def sample(self) -> th.Tensor:
        """SB3's gSDE sample, with the noise of the projected states scaled to their std."""
        noise = self.get_noise(self._latent_sde)
        if self.noise_scale is not None:
            # c (z^T W + sqrt(eps) xi) has variance c^2 (v + eps): the projected distribution's
            xi = th.randn_like(noise)
            scaled = self.noise_scale * (noise + math.sqrt(self.epsilon) * xi)
            noise = th.where(self.noise_active, scaled, noise)
        return self.distribution.mean + noise

    def unprojected_entropy(self) -> th.Tensor:
        return self.entropy_unprojected_


class _ProjectedSoftmaxDistribution(ProjectedDistribution):
    """What the soft-max and Bernoulli distributions share: the logits go through the layer's
    per-step form, which also gives the method's weight per state for the diagnostics."""

    projection: SoftmaxEntropyProjection | BernoulliEntropyProjection

    def _project(self, action_logits: th.Tensor) -> th.Tensor:
        logits, weight = self.projection.projected(action_logits)
        self.logits_unprojected = action_logits
        self.projection_weight = weight.detach()
        return logits

    def _diagnostics(self) -> dict[str, th.Tensor]:
        return {self.projection.weight_name: self.projection_weight}


class ProjectedCategoricalDistribution(_ProjectedSoftmaxDistribution, CategoricalDistribution):
    r"""SB3's ``CategoricalDistribution(action_dim)`` whose logits go through
    [`SoftmaxEntropyProjection`][projection_layers.SoftmaxEntropyProjection]: the tempered soft-max
    $\operatorname{softmax}(s z)$ on the bound (the default), or, with ``method="mixture"``, the
    mixture of Sec. 6, $\alpha r + (1-\alpha)/n$, $\alpha = (\log n - \beta)/(\log n -
    \mathcal H(r))$. One cheap bound test per call (the layer's
    [`projected()`][projection_layers.SoftmaxEntropyProjection]); the projection runs
    only where the bound binds in some state.
    """

    projection: SoftmaxEntropyProjection

    def proba_distribution(  # type: ignore[override]
        self, action_logits: th.Tensor
    ) -> ProjectedCategoricalDistribution:
        """Build a fresh ``Categorical`` from the projected log-probabilities.

        Args:
            action_logits: unprojected logits ``[batch, n]``.

        Returns:
            ``self``, holding the new ``torch.distributions.Categorical``.
        """
        self.distribution = Categorical(logits=self._project(action_logits))
        return self

    def unprojected_entropy(self) -> th.Tensor:
        return softmax_entropy(self.logits_unprojected)

    def _diagnostics(self) -> dict[str, th.Tensor]:
        logits = self.logits_unprojected
        return {"logit_spread": logits.amax(-1) - logits.amin(-1), **super()._diagnostics()}


class ProjectedMultiCategoricalDistribution(
    _ProjectedSoftmaxDistribution, MultiCategoricalDistribution
):
    r"""SB3's ``MultiCategoricalDistribution(action_dims)`` (``MultiDiscrete``) whose factors are
    tempered with one shared temperature, $p_g = \operatorname{softmax}(s z_g)$: the KL projection
    of the product onto $\sum_g \mathcal H(p_g) \ge \beta$ (see
    [`tempered`][projection_layers.tempered]), on the bound where it is active.
    """

    projection: SoftmaxEntropyProjection

    def proba_distribution(  # type: ignore[override]
        self, action_logits: th.Tensor
    ) -> ProjectedMultiCategoricalDistribution:
        """Build fresh ``Categorical`` factors from the projected log-probabilities.

        Args:
            action_logits: the factors' unprojected logits side by side, ``[batch, sum(nvec)]``.

        Returns:
            ``self``, holding the new list of ``torch.distributions.Categorical``.
        """
        logits = self._project(action_logits)
        sizes = list(self.projection.sizes)
        self.distribution = [Categorical(logits=split) for split in th.split(logits, sizes, dim=1)]
        return self

    def unprojected_entropy(self) -> th.Tensor:
        return softmax_entropy(self.logits_unprojected, self.projection.sizes)


class ProjectedBernoulliDistribution(_ProjectedSoftmaxDistribution, BernoulliDistribution):
    r"""SB3's ``BernoulliDistribution(action_dims)`` (``MultiBinary``) whose logits are tempered
    with one shared $s$, $x \mapsto s x$, so that the bits' total entropy is at least $\beta$
    ([`BernoulliEntropyProjection`][projection_layers.BernoulliEntropyProjection]).
    """

    projection: BernoulliEntropyProjection

    def proba_distribution(  # type: ignore[override]
        self, action_logits: th.Tensor
    ) -> ProjectedBernoulliDistribution:
        """Build a fresh ``Bernoulli`` from the projected logits.

        Args:
            action_logits: unprojected logits ``[batch, n]``.

        Returns:
            ``self``, holding the new ``torch.distributions.Bernoulli``.
        """
        self.distribution = Bernoulli(logits=self._project(action_logits))
        return self

    def unprojected_entropy(self) -> th.Tensor:
        return bernoulli_entropy(self.logits_unprojected)


_PROJECTED: dict[type[Distribution], type[ProjectedDistribution]] = {
    DiagGaussianDistribution: ProjectedDiagGaussianDistribution,
    StateDependentNoiseDistribution: ProjectedStateDependentNoiseDistribution,
    CategoricalDistribution: ProjectedCategoricalDistribution,
    MultiCategoricalDistribution: ProjectedMultiCategoricalDistribution,
    BernoulliDistribution: ProjectedBernoulliDistribution,
}


def _projection_layer(
    dist: Distribution, min_entropy: float, softmax_method: str | None, exact: bool
) -> nn.Module:
    if isinstance(dist, DiagGaussianDistribution | StateDependentNoiseDistribution):
        return GaussianEntropyProjection(min_entropy)  # softmax_method and exact do not apply
    method = DEFAULT_METHOD if softmax_method is None else softmax_method
    try:  # the layer checks the options; the message names the policy's keyword
        if isinstance(dist, CategoricalDistribution):
            return SoftmaxEntropyProjection(min_entropy, exact=exact, method=method)
        if isinstance(dist, MultiCategoricalDistribution):
            sizes = [int(n) for n in dist.action_dims]
            return SoftmaxEntropyProjection(min_entropy, exact=exact, method=method, sizes=sizes)
        return BernoulliEntropyProjection(min_entropy, method=method, exact=exact)
    except ValueError as err:
        raise ValueError(
            f"softmax_method={softmax_method!r}, exact={exact} for a {type(dist).__name__}: {err}"
        ) from None


def projected_distribution(
    dist: Distribution,
    min_entropy: float,
    softmax_method: str | None = None,
    exact: bool = False,
) -> ProjectedDistribution:
    r"""The projected twin of one of SB3's distributions, with its projection layer.

    The twin takes over the state of ``dist`` (action dimensions, gSDE's exploration matrices)
    and holds a new projection layer as `ProjectedDistribution.projection`, with bound
    ``min_entropy``. A distribution that is already projected is returned as it is.

    Args:
        dist: a ``DiagGaussianDistribution``, ``StateDependentNoiseDistribution`` (without
            squashing), ``CategoricalDistribution``, ``MultiCategoricalDistribution`` or
            ``BernoulliDistribution``, of exactly these classes (as ``make_proba_distribution``
            builds them), or a `ProjectedDistribution`.
        min_entropy: $\beta$ in nats.
        softmax_method: the soft-max projection, a key of
            [`METHODS`][projection_layers.softmax.METHODS] (``None``: the default,
            ``"tempered"``); the products (``MultiCategorical``, ``Bernoulli``) take only the
            methods defined for products; Gaussians: ignored.
        exact: the method's exact variant (``"mixture"`` only, see
            [`SoftmaxEntropyProjection`][projection_layers.SoftmaxEntropyProjection]); ignored for
            Gaussians.

    Returns:
        The projected distribution.

    Raises:
        ValueError: for another distribution class, a squashed gSDE distribution, or a soft-max
            method or option that does not apply (the layer's message, naming
            ``softmax_method``).
    """
    if isinstance(dist, ProjectedDistribution):
        return dist
    cls = _PROJECTED.get(type(dist))
    if cls is None:
        raise ValueError(
            f"the entropy projection covers SB3's {', '.join(c.__name__ for c in _PROJECTED)}, "
            f"got a {type(dist).__name__}: a policy with another distribution must give "
            "self.action_dist a subclass of rl.distributions.ProjectedDistribution whose "
            "proba_distribution enforces the bound"
        )
    if isinstance(dist, StateDependentNoiseDistribution) and dist.bijector is not None:
        raise ValueError(
            "squash_output=True is not supported: the entropy of tanh(N(mu, sigma^2)) has no "
            "closed form, falls to -inf as sigma grows, and its maximum over sigma falls without "
            "bound as |mu| grows, so no projection of the std guarantees H >= beta; use "
            "squash_output=False (SB3 then clips actions to the Box bounds)"
        )
    projection = _projection_layer(dist, float(min_entropy), softmax_method, bool(exact))
    twin = _twin(cls, dist)
    twin.projection = projection
    return twin


def _twin(cls: type[ProjectedDistribution], dist: Distribution) -> ProjectedDistribution:
    """A ``cls`` built with the constructor arguments of ``dist``, holding gSDE's sampled state."""
    if isinstance(dist, StateDependentNoiseDistribution):
        twin = cls(  # type: ignore[call-arg]
            dist.action_dim,
            full_std=dist.full_std,
            use_expln=dist.use_expln,
            squash_output=dist.bijector is not None,
            learn_features=dist.learn_features,
            epsilon=dist.epsilon,
        )
        twin.latent_sde_dim = dist.latent_sde_dim  # type: ignore[attr-defined]
        for name in ("weights_dist", "exploration_mat", "exploration_matrices"):
            if hasattr(dist, name):  # set by proba_distribution_net / sample_weights
                setattr(twin, name, getattr(dist, name))
        return twin
    if isinstance(dist, MultiCategoricalDistribution | BernoulliDistribution):
        return cls(dist.action_dims)  # type: ignore[call-arg]
    return cls(dist.action_dim)  # type: ignore[call-arg, attr-defined]
