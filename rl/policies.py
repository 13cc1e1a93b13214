r"""Stable-Baselines3 actor-critic policies with a hard entropy bound (Sec. 6, Eq. 7).

`ProjectedPolicyMixin` turns any SB3 ``ActorCriticPolicy`` subclass into one whose every action
distribution satisfies

$$
\mathcal H(\pi(\cdot|s)) \ge \beta \quad \text{for all } s \qquad (7)
$$

($\mathcal H$ of the whole action distribution: summed over the dimensions of a Gaussian and
over the factors of ``MultiDiscrete`` and ``MultiBinary`` actions). It swaps the policy's
``action_dist`` for its projected twin of [`rl.distributions`][rl.distributions] (same network,
same parameters; the projection sits in ``proba_distribution``), so rollouts (``forward``), PPO's
``evaluate_actions`` and TRPO's ``get_distribution`` all see the projected distribution, and
TRPO's Fisher-vector products differentiate twice through it.

The three policies of SB3's aliases, with SB3's own feature extractors:

| alias | class | features extractor |
|---|---|---|
| ``"MlpPolicy"`` | `ProjectedActorCriticPolicy` | ``FlattenExtractor`` |
| ``"CnnPolicy"`` | `ProjectedActorCriticCnnPolicy` | ``NatureCNN`` |
| ``"MultiInputPolicy"`` | `ProjectedMultiInputActorCriticPolicy` | ``CombinedExtractor`` |

(each the projected version of SB3's ``ActorCriticPolicy``, ``ActorCriticCnnPolicy``,
``MultiInputActorCriticPolicy``).

Any other ``ActorCriticPolicy`` subclass gets the projection from `projected_policy_class()`.

The bound $\beta$ is a float64 buffer of the projection layer ``action_projection`` (saved, loaded
and moved with the policy, not a parameter), exposed as the float property `min_entropy`.

`DEFAULT_SOFTMAX_METHOD` is the soft-max projection unless ``softmax_method`` says otherwise; the
policy passes ``softmax_method`` and ``exact`` to its projection layer, which checks them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import Distribution
from stable_baselines3.common.policies import (
    ActorCriticCnnPolicy,
    ActorCriticPolicy,
    MultiInputActorCriticPolicy,
)
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from projection_layers.functional import DEFAULT_METHOD, gaussian_entropy_log_std
from rl.distributions import (
    ProjectedDiagGaussianDistribution,  # noqa: F401  (re-exported: rl.policies names it too)
    ProjectedDistribution,
    ProjectedStateDependentNoiseDistribution,
    max_bound,
    max_entropy,
    max_log_std,
    projected_distribution,
)

__all__ = [
    "DEFAULT_SOFTMAX_METHOD",
    "ProjectedActorCriticCnnPolicy",
    "ProjectedActorCriticPolicy",
    "ProjectedMultiInputActorCriticPolicy",
    "ProjectedPolicyMixin",
    "default_entropy_end",
    "default_entropy_start",
    "projected_policy_class",
]

DEFAULT_SOFTMAX_METHOD = DEFAULT_METHOD
r"""The soft-max projection when ``softmax_method`` is not given, the layers' default
([`DEFAULT_METHOD`][projection_layers.softmax.DEFAULT_METHOD]): the tempered soft-max
$\operatorname{softmax}(s z)$, the KL projection onto the bound (see
[`tempered`][projection_layers.tempered]). On BitFlip the paper's mixture with the
uniform distribution (Sec. 6, ``softmax_method="mixture"``) lets the soft-max behind it saturate
while the bound holds, and PPO-Inq collapses when the bound is released; the tempered projection
is invariant to the logits' scale and does not (see the Fig. 2 results). It costs more per call
(a root solve instead of a closed form). ``MultiDiscrete`` and ``MultiBinary`` always use it."""

_PRODUCT_SPACES = (spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)


def _check_action_space(action_space: spaces.Space) -> None:
    if not isinstance(action_space, (spaces.Box, *_PRODUCT_SPACES)):
        raise ValueError(
            "action_space must be Box, Discrete, MultiDiscrete or MultiBinary for an "
            f"entropy-projected policy, got {type(action_space).__name__}"
        )
    if isinstance(action_space, spaces.MultiDiscrete) and action_space.nvec.ndim != 1:
        raise ValueError(
            f"action_space MultiDiscrete must have a flat nvec, got shape {action_space.nvec.shape}"
            " (SB3's MultiCategoricalDistribution splits one vector of logits)"
        )


def default_entropy_end(
    action_space: spaces.Space, log_std_init: float = 0.0, std_ratio: float = 0.1
) -> float:
    r"""The default final (and, for the policy alone, constant) entropy bound.

    * ``Discrete``, ``MultiDiscrete``, ``MultiBinary``: 0.0, i.e. no constraint (every
      distribution on a finite set has entropy >= 0); a schedule that ends there releases the
      constraint at its last iteration.
    * ``Box`` with d dimensions (also with gSDE): the entropy of a Gaussian whose std is
      ``std_ratio`` (a tenth) times ``exp(log_std_init)`` in every dimension,
      $\tfrac d2\log(2\pi e) + d\,(\text{log\_std\_init} + \log\text{std\_ratio})$
      (``-0.88`` for ``d = 1`` and ``log_std_init = 0``).

    Args:
        action_space: a ``Box``, ``Discrete``, ``MultiDiscrete`` or ``MultiBinary`` space.
        log_std_init: the policy's initial log-std (``Box`` only).
        std_ratio: the final std over the initial one (``Box`` only), in ``(0, inf)``.

    Returns:
        The bound, in nats.

    Raises:
        ValueError: for another space or ``std_ratio <= 0``.
    """
    _check_action_space(action_space)
    if isinstance(action_space, _PRODUCT_SPACES):
        return 0.0
    if not std_ratio > 0:
        raise ValueError(f"std_ratio must be in (0, inf), got {std_ratio}")
    d = int(math.prod(action_space.shape))
    log_std = th.full((d,), float(log_std_init) + math.log(std_ratio), dtype=th.float64)
    return float(gaussian_entropy_log_std(log_std))


def default_entropy_start(action_space: spaces.Space, log_std: th.Tensor | None = None) -> float:
    r"""The default first bound of a schedule: (just below) the entropy of the initial policy.

    * ``Discrete(n)``, ``MultiDiscrete(nvec)``, ``MultiBinary(n)``: 0.99 times the largest
      entropy, $0.99 \log n$, $0.99 \sum_g \log n_g$, $0.99\, n \log 2$. The initial policy is
      uniform up to the 0.01-gain initialisation of SB3's action layer, so its entropy is the
      maximum to float precision; the bound sits 1% below it because at the maximum the projected
      policy is uniform for every parameter value and its gradient vanishes (TRPO then divides by
      zero).
    * ``Box``: the entropy of the Gaussian with log-std ``log_std`` ``[d]`` (the policy's current,
      i.e. initial, log-std), $\tfrac d2\log(2\pi e) + \sum_i \log\sigma_i$. (With gSDE the std
      depends on the state: see `ProjectedPolicyMixin.initial_entropy_bound`.)

    Args:
        action_space: a ``Box``, ``Discrete``, ``MultiDiscrete`` or ``MultiBinary`` space.
        log_std: the policy's log-std parameter ``[d]`` (``Box`` only).

    Returns:
        The bound, in nats.

    Raises:
        ValueError: for another space, or a ``Box`` without a ``[d]`` log-std.
    """
    _check_action_space(action_space)
    if isinstance(action_space, _PRODUCT_SPACES):
        return 0.99 * max_entropy(action_space)
    if log_std is None or log_std.dim() != 1:
        raise ValueError(
            "log_std [d] is required for Box action spaces (gSDE's std depends on the state: use "
            "the policy's initial_entropy_bound(obs))"
        )
    return float(gaussian_entropy_log_std(log_std.detach().double()))


class ProjectedPolicyMixin:
    r"""Makes an SB3 ``ActorCriticPolicy`` subclass satisfy $\mathcal H(\pi(\cdot|s)) \ge \beta$
    (Eq. 7) in every state; list it first among the bases:
    ``class MyProjected(ProjectedPolicyMixin, MyActorCriticPolicy)`` (or use
    `projected_policy_class()`).

    Takes every argument of the policy it is mixed into plus the keywords below. After the base
    class has built its networks, ``action_dist`` is replaced by its projected twin
    ([`projected_distribution()`][rl.distributions.projected_distribution]) and the projection
    layer becomes the submodule ``action_projection``. Used alone
    (``PPO(ProjectedActorCriticPolicy, env)``) the bound stays constant; [`PPOInq`][rl.algos.PPOInq]
    / [`TRPOInq`][rl.algos.TRPOInq] (or
    [`EntropyScheduleCallback`][rl.callbacks.EntropyScheduleCallback]) lower it every iteration.

    What a custom subclass must provide: an ``action_dist`` of one of SB3's five distribution
    classes (as ``make_proba_distribution`` builds them) or a
    [`ProjectedDistribution`][rl.distributions.ProjectedDistribution] of its own, and a
    ``_get_action_dist_from_latent`` (SB3's, or an override) that builds the distribution with
    ``self.action_dist.proba_distribution(...)``. Anything else raises ``ValueError``.

    Args:
        observation_space: observation space.
        action_space: ``Box``, ``Discrete``, ``MultiDiscrete`` or ``MultiBinary``.
        lr_schedule: learning-rate schedule.
        *args: positional arguments of the base policy.
        min_entropy: the bound $\beta$ in nats (entropy of the whole action distribution);
            ``None`` uses `default_entropy_end()`. At most the largest entropy of the space:
            $\log n$ (``Discrete(n)``), $\sum_g \log n_g$ (``MultiDiscrete``), $n \log 2$
            (``MultiBinary(n)``); any finite value for ``Box``.
        softmax_method: the soft-max projection. ``Discrete``: ``"mixture"`` (the paper's mixture
            with the uniform distribution, Sec. 6) or ``"tempered"``
            ($\operatorname{softmax}(s z)$, the KL projection onto the bound, which cannot
            saturate behind a mixture; see [`tempered`][projection_layers.tempered]); ``None``:
            `DEFAULT_SOFTMAX_METHOD` (tempered).
            ``MultiDiscrete``/``MultiBinary``: the methods defined for products (the tempered
            one; ``"mixture"`` raises). ``Box``: not used.
        exact: with ``softmax_method="mixture"`` only: mix so that the entropy lands exactly on
            the bound where it is active (``SoftmaxEntropyProjection(exact=True)``) instead of
            the closed form of Sec. 6, which lands inside; with another method it raises. (For
            ``Box`` Prop. 2 is already on the boundary; the flag changes nothing there.)
        **kwargs: keyword arguments of the base policy (``net_arch``, ``activation_fn``,
            ``ortho_init``, ``log_std_init``, ``use_sde``, ``features_extractor_class``, ...);
            ``squash_output=True`` is rejected (see [`rl.distributions`][rl.distributions]).

    Raises:
        ValueError: for an unsupported action space, ``squash_output=True``, a bound out of
            range, a soft-max method that does not apply, or a base policy that does not provide
            what is listed above.
    """

    action_dist: ProjectedDistribution
    action_projection: nn.Module
    action_space: spaces.Space
    log_std_init: float

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Any,
        *args: Any,
        min_entropy: float | None = None,
        softmax_method: str | None = None,
        exact: bool = False,
        **kwargs: Any,
    ) -> None:
        _check_action_space(action_space)
        method = DEFAULT_SOFTMAX_METHOD if softmax_method is None else softmax_method
        super().__init__(observation_space, action_space, lr_schedule, *args, **kwargs)  # type: ignore[call-arg]
        if min_entropy is None:
            min_entropy = default_entropy_end(action_space, getattr(self, "log_std_init", 0.0))
        self._check_min_entropy(min_entropy)
        self.action_dist = projected_distribution(
            self.action_dist, float(min_entropy), method, exact
        )
        self.action_projection = self.action_dist.projection.to(self.device)  # type: ignore[attr-defined]
        self.softmax_method = method
        self.exact = bool(exact)

    def _check_min_entropy(self, value: Any) -> None:
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"min_entropy must be a float, got {value!r}") from None
        if not math.isfinite(value):
            raise ValueError(f"min_entropy must be finite, got {value}")
        dtype = next(self.parameters()).dtype  # type: ignore[attr-defined]
        top = max_bound(self.action_space, dtype)
        if value > top + 1e-12:
            what = (
                f"the largest entropy of a {str(dtype).removeprefix('torch.')} Gaussian on "
                f"{self.action_space} whose stds stay below exp({max_log_std(dtype):.4g}), "
                "beyond which its variance or its actions overflow"
                if isinstance(self.action_space, spaces.Box)
                else f"the largest entropy of {self.action_space}"
            )
            raise ValueError(
                f"min_entropy must be <= {top:.6g}, {what} (allowed range (-inf, {top:.6g}]), "
                f"got {value}"
            )

    @property
    def min_entropy(self) -> float:
        r"""The bound $\beta$ in force (nats), stored in a float64 buffer."""
        return float(self.action_projection.min_entropy)

    @min_entropy.setter
    def min_entropy(self, value: float) -> None:
        self._check_min_entropy(value)
        self.action_projection.min_entropy = float(value)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()  # type: ignore[misc]
        data["min_entropy"] = self.min_entropy
        data["softmax_method"] = self.softmax_method
        data["exact"] = self.exact
        return data

    def _get_action_dist_from_latent(self, latent_pi: th.Tensor) -> Distribution:
        """The base policy's distribution, which its projected ``action_dist`` built (checked).

        Args:
            latent_pi: latent code of the actor ``[batch, latent_dim]``.

        Returns:
            The projected distribution, holding fresh ``torch.distributions`` objects.

        Raises:
            ValueError: if the base policy built a distribution that is not projected.
        """
        dist = super()._get_action_dist_from_latent(latent_pi)  # type: ignore[misc]
        if not isinstance(dist, ProjectedDistribution):
            raise ValueError(
                f"{type(self).__name__}._get_action_dist_from_latent returned a "
                f"{type(dist).__name__}, which is not projected: build it with "
                "self.action_dist.proba_distribution(...), which enforces the entropy bound"
            )
        return dist

    def entropy_stats(self, obs: PyTorchObs) -> dict[str, th.Tensor]:
        """Per-state entropies before and after the projection (no gradient).

        Args:
            obs: a batch of observations (tensors on the policy's device; a dict of them for dict
                observation spaces).

        Returns:
            See
            [`ProjectedDistribution.entropy_stats`][rl.distributions.ProjectedDistribution.entropy_stats].
        """
        with th.no_grad():
            return self.get_distribution(obs).entropy_stats()  # type: ignore[attr-defined]

    def initial_entropy_bound(
        self, obs: np.ndarray | dict[str, np.ndarray] | PyTorchObs | None = None
    ) -> float | None:
        r"""The default first bound of a schedule for this policy (just below its entropy now).

        `default_entropy_start()` of the action space, except with gSDE, whose std depends on
        the state: there it is the smallest entropy of the policy over ``obs`` (the environments'
        first observations, when a schedule starts), and ``None`` without ``obs``.

        Args:
            obs: a batch of observations (arrays or tensors), for gSDE.

        Returns:
            The bound in nats, or ``None`` (gSDE without observations).
        """
        if isinstance(self.action_dist, ProjectedStateDependentNoiseDistribution):
            if obs is None:
                return None
            values = obs.values() if isinstance(obs, dict) else (obs,)
            if not all(isinstance(v, th.Tensor) for v in values):
                obs, _ = self.obs_to_tensor(obs)  # type: ignore[attr-defined]
            return float(self.entropy_stats(obs)["entropy_unprojected"].min())
        return default_entropy_start(self.action_space, getattr(self, "log_std", None))


class ProjectedActorCriticPolicy(ProjectedPolicyMixin, ActorCriticPolicy):
    r"""SB3's ``ActorCriticPolicy`` (``"MlpPolicy"``) with $\mathcal H(\pi(\cdot|s)) \ge \beta$
    in every state; arguments and behaviour of `ProjectedPolicyMixin`.

    * ``Box``: ``N(f(s), diag(sigma^2))`` with SB3's state-independent log-std $\lambda$ and
      $\sigma_i = \exp(\max(\lambda_i, \lambda_i - h(\lambda, \beta)/d))$ (Prop. 2, Eq. 5),
      computed once per call; with ``use_sde=True`` the same per state on gSDE's std.
    * ``Discrete``: the logits go through
      [`SoftmaxEntropyProjection`][projection_layers.SoftmaxEntropyProjection] with one bound
      check per call: where $\mathcal H(\mathrm{softmax}(f(s))) < \beta$ the soft-max is
      tempered onto the bound, $\operatorname{softmax}(s z)$ (the default), or mixed with the
      uniform distribution, $\alpha r + (1-\alpha)/n$,
      $\alpha = (\log n - \beta)/(\log n - \mathcal H(r))$ (``softmax_method="mixture"``,
      Sec. 6).
    * ``MultiDiscrete``, ``MultiBinary``: the factors are tempered with one shared temperature.
    """


class ProjectedActorCriticCnnPolicy(ProjectedPolicyMixin, ActorCriticCnnPolicy):
    """SB3's ``ActorCriticCnnPolicy`` (``"CnnPolicy"``, ``NatureCNN`` features) with the entropy
    bound of `ProjectedPolicyMixin`."""


class ProjectedMultiInputActorCriticPolicy(ProjectedPolicyMixin, MultiInputActorCriticPolicy):
    """SB3's ``MultiInputActorCriticPolicy`` (``"MultiInputPolicy"``, ``CombinedExtractor``
    features, for ``Dict`` observations) with the entropy bound of `ProjectedPolicyMixin`."""


_CANONICAL: dict[type, type[ProjectedPolicyMixin]] = {
    ActorCriticPolicy: ProjectedActorCriticPolicy,
    ActorCriticCnnPolicy: ProjectedActorCriticCnnPolicy,
    MultiInputActorCriticPolicy: ProjectedMultiInputActorCriticPolicy,
}
_DERIVED: dict[type, type[ProjectedPolicyMixin]] = {}


def projected_policy_class(policy_class: type) -> type[ProjectedPolicyMixin]:
    """The entropy-projected version of an ``ActorCriticPolicy`` subclass.

    Projected classes are returned as they are, SB3's three policies map to
    `ProjectedActorCriticPolicy`, `ProjectedActorCriticCnnPolicy` and
    `ProjectedMultiInputActorCriticPolicy`, and any other subclass ``P`` to a class
    ``ProjectedP(ProjectedPolicyMixin, P)``, built once per ``P``.

    Args:
        policy_class: an ``ActorCriticPolicy`` subclass.

    Returns:
        A subclass of `ProjectedPolicyMixin` and of ``policy_class``.

    Raises:
        ValueError: if ``policy_class`` is not an ``ActorCriticPolicy`` subclass.
    """
    if not (isinstance(policy_class, type) and issubclass(policy_class, ActorCriticPolicy)):
        raise ValueError(
            "policy must be an ActorCriticPolicy subclass (or 'MlpPolicy', 'CnnPolicy', "
            f"'MultiInputPolicy') for the entropy projection, got {policy_class!r}"
        )
    if issubclass(policy_class, ProjectedPolicyMixin):
        return policy_class
    if policy_class in _CANONICAL:
        return _CANONICAL[policy_class]
    if policy_class not in _DERIVED:
        _DERIVED[policy_class] = type(
            f"Projected{policy_class.__name__}",
            (ProjectedPolicyMixin, policy_class),
            {
                "__module__": policy_class.__module__,
                "__doc__": f"{policy_class.__name__} with the entropy bound of "
                "rl.policies.ProjectedPolicyMixin.",
            },
        )
    return _DERIVED[policy_class]
