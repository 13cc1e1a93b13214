r"""The per-iteration entropy-bound schedule and the entropy metrics, as SB3 callbacks.

**The schedule.** `LinearEntropySchedule`: $\beta$ falls linearly once per policy iteration
from ``start`` to ``end`` (Sec. 7: "a $\beta$ decreasing linearly every iteration"). With $K$
iterations to the end (those of the ``learn`` call, or ``end_iteration``), iteration $k$ uses

$$
\beta_k = \beta_{start} + (\beta_{end} - \beta_{start})\,\min\Big(\frac{k}{K - 1}, 1\Big)
$$

($\beta_0 = \beta_{start}$, $\beta_{K-1} = \beta_{end}$, constant afterwards; one iteration
uses $\beta_{start}$). A continued ``learn(..., reset_num_timesteps=False)`` never jumps:
without ``end_iteration`` it starts from the bound in force, $\beta_{last}$, and falls
linearly to $\beta_{end}$ over its own $K'$ iterations,
$\beta_{k_0 + j} = \beta_{last} + (\beta_{end} - \beta_{last})\,\frac{j+1}{K'}$; with
``end_iteration`` it continues the same line. ``learn`` with ``reset_num_timesteps=True``
restarts the schedule from $\beta_{start}$.

**The metrics.** `EntropyMetricsCallback` logs, once per iteration, through SB3's logger (hence
to ``tensorboard_log``) and into `history`:

| tag | meaning |
|---|---|
| ``policy/min_entropy`` | the bound $\beta$ in force for the rollout (projected policies) |
| ``policy/entropy``, ``policy/entropy_min`` | mean and minimum entropy of the policy |
| ``policy/entropy_unprojected`` | mean entropy before the projection |
| ``policy/entropy_unprojected_min`` | minimum entropy before the projection |
| ``policy/active_fraction`` | share of the rollout's states where the projection is active |
| ``policy/logit_spread`` | ``Discrete``: mean of the largest minus the smallest unprojected logit |
| ``policy/mixture_weight`` | the mixture's $\alpha$, mean over the states where it acts |
| ``policy/inverse_temperature`` | the tempered projection's $s$, likewise |
| ``policy/kl_old_new`` | mean $\mathrm{KL}(\pi_{old}\|\pi_{new})$ of the iteration's update (1) |
| ``policy/kl_next_mean``, ``_p99``, ``_max`` | how far the acting policy moved per state (2) |

(1) Between the policy before and after the update trained on the iteration's rollout, on
that rollout's states; the mean of SB3's ``kl_divergence``, the quantity TRPO bounds by
``target_kl``: per state and action dimension for Gaussians and Bernoulli bits, per state
(summed over the factors) for ``MultiDiscrete``.

(2) $\mathrm{KL}(\pi_k(\cdot|s)\|\pi_{k-1}(\cdot|s))$ of the whole action distribution,
between the policy that collected this rollout and the one that collected the last, on this
rollout's states, which the last update did not see: the mean, 99th percentile and maximum
over the states. It is what a per-state trust region such as
[`PPOProj`][rl.ppo_proj.PPOProj]'s bounds, measured the same way for every algorithm (in
float64; a copy of the policy is kept between rollouts, also from one ``learn`` call of the same
model to the next). Empty in a model's first iteration (and the first after it is loaded from a
file) and for distributions other than Gaussian, categorical and Bernoulli ones.

Everything else is computed on the states of the rollout, the same way for PPO and TRPO.

[`PPOInq`][rl.algos.PPOInq] and [`TRPOInq`][rl.algos.TRPOInq] write an iteration's log after
its update (SB3 writes it between rollout and update), so a ``learn`` of N iterations logs N
points, each at the step where its rollout ended, with the KL of its own update and that
update's ``train/*`` values. With another algorithm the callback learns of an update only when
the next rollout starts: ``kl_old_new`` then goes into `history` at once and to the logger
with SB3's next write, like SB3's own ``train/*`` values (the last update's into `history`
only).

`EntropyScheduleCallback` (a metrics callback that also sets the bound) changes $\beta$ in
``_on_rollout_start``, never at the end of a rollout: rollout and update must see the same
distribution, or PPO's stored log-probabilities are wrong. [`PPOInq`][rl.algos.PPOInq] and
[`TRPOInq`][rl.algos.TRPOInq] add it to every ``learn`` call themselves.
"""

from __future__ import annotations

import copy
import math
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import CategoricalDistribution, kl_divergence

from rl.distributions import ProjectedDistribution
from rl.policies import ProjectedPolicyMixin

__all__ = [
    "DRIFT_KEYS",
    "EntropyMetricsCallback",
    "EntropyScheduleCallback",
    "LinearEntropySchedule",
    "rollout_observations",
]


@dataclass
class LinearEntropySchedule:
    r"""The bound $\beta_k$ of policy iteration k (see the module docstring for the rule).

    The state (``iteration``, the anchor of the current linear piece, ``last_value``) is plain
    data, so the schedule is pickled with the algorithm by SB3's ``save``.

    Args:
        start: $\beta_{start}$ in nats; ``None`` is resolved by the callback at the first
            ``learn``
            ([`initial_entropy_bound()`][rl.policies.ProjectedPolicyMixin.initial_entropy_bound]).
        end: $\beta_{end}$ in nats.
        end_iteration: the number of iterations to reach ``end`` (it is reached at iteration
            ``end_iteration - 1`` and kept); ``None``: the iterations of each ``learn`` call.
    """

    start: float | None
    end: float
    end_iteration: int | None = None
    iteration: int = 0
    anchor_iteration: int = 0
    anchor_value: float | None = None
    final_iteration: int = 0
    last_value: float | None = None

    def __post_init__(self) -> None:
        for name in ("start", "end"):
            value = getattr(self, name)
            if value is None and name == "start":
                continue
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite float, got {value!r}")
            setattr(self, name, float(value))
        if self.end_iteration is not None and (
            isinstance(self.end_iteration, bool)
            or not isinstance(self.end_iteration, int)
            or self.end_iteration < 1
        ):
            raise ValueError(
                f"end_iteration must be an int >= 1 or None, got {self.end_iteration!r}"
            )

    def begin(self, n_iterations: int, restart: bool) -> None:
        """Lay out the linear piece of a ``learn`` call of ``n_iterations`` iterations.

        Args:
            n_iterations: number of policy iterations of the call, >= 1.
            restart: start again from ``start`` (a fresh ``learn``); otherwise continue from the
                bound in force (``reset_num_timesteps=False``).
        """
        if n_iterations < 1:
            raise ValueError(f"n_iterations must be >= 1, got {n_iterations}")
        if self.start is None:
            raise ValueError("start must be resolved to a float before the schedule begins")
        if self.end_iteration is not None:  # one line for all calls, by the iteration index
            if restart or self.last_value is None:
                self.iteration = 0
            self.anchor_iteration, self.anchor_value = 0, self.start
            self.final_iteration = self.end_iteration - 1
        elif restart or self.last_value is None:
            self.iteration = 0
            self.anchor_iteration, self.anchor_value = 0, self.start
            self.final_iteration = n_iterations - 1
        else:
            self.anchor_iteration, self.anchor_value = self.iteration - 1, self.last_value
            self.final_iteration = self.iteration + n_iterations - 1

    def value(self, iteration: int) -> float:
        """$\\beta$ at ``iteration`` on the current linear piece (clamped at its ends)."""
        v0 = self.start if self.anchor_value is None else self.anchor_value
        span = self.final_iteration - self.anchor_iteration
        if span <= 0:
            return float(v0)
        frac = min(max((iteration - self.anchor_iteration) / span, 0.0), 1.0)
        return float(v0 + (self.end - v0) * frac)

    def step(self) -> float:
        """The bound of the next iteration; advances the iteration counter."""
        value = self.value(self.iteration)
        self.iteration += 1
        self.last_value = value
        return value


def rollout_observations(model: Any) -> th.Tensor | dict[str, th.Tensor]:
    """The observations of the model's rollout buffer as one batch ``[n_steps * n_envs, ...]``,
    on the model's device: a tensor, or a dict of them for ``Dict`` observation spaces (SB3's
    ``DictRolloutBuffer``). Images stay as stored (``uint8``); the policy normalises them.

    Args:
        model: an SB3 on-policy algorithm after a rollout.

    Returns:
        The observations, as the policy's ``get_distribution`` takes them.
    """
    buf = model.rollout_buffer
    obs = buf.observations
    if isinstance(obs, dict):
        return {
            key: th.as_tensor(value.reshape(-1, *buf.obs_shape[key]), device=model.device)
            for key, value in obs.items()
        }
    return th.as_tensor(obs.reshape(-1, *buf.obs_shape), device=model.device)


_LOGGED = (
    "min_entropy",
    "entropy",
    "entropy_min",
    "entropy_unprojected",
    "entropy_unprojected_min",
    "active_fraction",
    "logit_spread",
    "mixture_weight",
    "inverse_temperature",
    "kl_next_mean",
    "kl_next_p99",
    "kl_next_max",
)
"""History entries that also go to SB3's logger as ``policy/<key>``."""


DRIFT_KEYS = ("kl_next_mean", "kl_next_p99", "kl_next_max")
"""The history entries of the drift (2), in the order mean, 99th percentile, max."""

_ACTING_STATES: weakref.WeakKeyDictionary[Any, dict[str, th.Tensor]] = weakref.WeakKeyDictionary()
"""Model -> the ``state_dict`` of the policy that collected its last rollout (for
``kl_next_*``): kept beside the model, not in it, so that it outlives a callback (one ``learn``
call) but is never saved with the model."""


def _projection_diagnostics(stats: dict[str, th.Tensor], active: th.Tensor | None) -> dict:
    """Means of a soft-max policy's diagnostics over the rollout's states: the logit spread over
    all states, the mixture weight or inverse temperature over the states where the projection
    is active (None where there is none)."""
    out: dict[str, float | None] = {}
    if "logit_spread" in stats:
        out["logit_spread"] = float(stats["logit_spread"].mean())
    for key in ("mixture_weight", "inverse_temperature"):
        if key in stats:
            values = stats[key][active] if active is not None else stats[key]
            out[key] = float(values.mean()) if values.numel() else None
    return out


class EntropyMetricsCallback(BaseCallback):
    """Per-iteration entropy metrics for any SB3 on-policy actor-critic (see module docstring).

    Works with plain ``PPO``/``TRPO`` policies too (then only the entropies, ``logit_spread``,
    ``kl_old_new`` and the returns are filled). Each entry of `history` is a dict with
    ``iteration``, ``timesteps`` (at the end of the rollout), the logged metrics of the module
    docstring by their names without ``policy/`` (``logit_spread``, ``mixture_weight`` and
    ``inverse_temperature`` only where they apply; ``kl_old_new`` is ``None`` until the update
    is made), ``return_mean`` (mean return of the episodes that ended during the rollout,
    ``None`` if none did) and ``n_episodes``; missing values are ``None``.

    Args:
        history: list to append to (e.g. one owned by the algorithm); a new one if ``None``.
        verbose: SB3 verbosity.
    """

    def __init__(self, history: list[dict[str, Any]] | None = None, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.history: list[dict[str, Any]] = [] if history is None else history
        self._old_obs: th.Tensor | None = None
        self._old_dist: Any = None
        self._returns: list[float] = []

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", ()):
            if "episode" in info:
                self._returns.append(float(info["episode"]["r"]))
        return True

    def end_update(self) -> None:
        r"""Compute $\mathrm{KL}(\pi_{old}\|\pi_{new})$ of the update made since the last rollout,
        on that rollout's states, into the history and SB3's logger; nothing if it is done.

        [`PPOInq`][rl.algos.PPOInq] and [`TRPOInq`][rl.algos.TRPOInq] call it right after each
        update; with other algorithms the callback calls it when the next rollout starts or
        training ends.
        """
        if self._old_dist is None:
            return
        with th.no_grad():
            new_dist = self.model.policy.get_distribution(self._old_obs)
            kl = float(kl_divergence(self._old_dist, new_dist).mean())
        self.logger.record("policy/kl_old_new", kl)
        if self.history:
            self.history[-1]["kl_old_new"] = kl
        self._old_obs, self._old_dist = None, None

    def _on_rollout_start(self) -> None:
        self.end_update()
        self._returns = []

    def _on_rollout_end(self) -> None:
        policy = self.model.policy
        obs = rollout_observations(self.model)
        with th.no_grad():
            self._old_dist = copy.copy(policy.get_distribution(obs))
            self._old_obs = obs
            if isinstance(self._old_dist, ProjectedDistribution):
                stats = self._old_dist.entropy_stats()
                entropy, raw = stats["entropy"], stats["entropy_unprojected"]
                mask = stats["active"]
                active = float(mask.float().mean())
                bound: float | None = self._old_dist.min_entropy
            else:
                entropy = self._old_dist.entropy()  # None for squashed Gaussians (no closed form)
                raw, active, bound, mask = entropy, None, None, None
                stats = {}
                logits = getattr(self._old_dist.distribution, "logits", None)
                if isinstance(self._old_dist, CategoricalDistribution) and logits is not None:
                    stats["logit_spread"] = logits.amax(-1) - logits.amin(-1)
        entry = {
            "iteration": len(self.history),
            "timesteps": int(self.model.num_timesteps),
            "min_entropy": bound,
            "entropy": None if entropy is None else float(entropy.mean()),
            "entropy_min": None if entropy is None else float(entropy.min()),
            "entropy_unprojected": None if raw is None else float(raw.mean()),
            "entropy_unprojected_min": None if raw is None else float(raw.min()),
            "active_fraction": active,
            "return_mean": float(np.mean(self._returns)) if self._returns else None,
            "n_episodes": len(self._returns),
            "kl_old_new": None,
        }
        entry.update(_projection_diagnostics(stats, mask))
        entry.update(self._drift(obs, self._old_dist))
        self.history.append(entry)
        for key in _LOGGED:
            if entry.get(key) is not None:
                self.logger.record(f"policy/{key}", entry[key])

    def _on_training_end(self) -> None:
        self.end_update()

    def _drift(self, obs: Any, dist: Any) -> dict[str, float | None]:
        """``kl_next_*`` (see the module docstring) of the policy that collected this rollout,
        whose distribution on its states is ``dist``; keeps a copy of that policy's state (its
        ``state_dict``, bound included) for the next rollout, where it is loaded into the policy
        for one ``get_distribution`` and the current state put back. (A ``deepcopy`` of the
        policy fails where its distribution holds tensors of a graph, as gSDE's exploration
        matrices.)"""
        from rl.trust_region import family_of

        policy = self.model.policy
        previous = _ACTING_STATES.get(self.model)
        current = {k: v.detach().clone() for k, v in policy.state_dict().items()}
        _ACTING_STATES[self.model] = current
        out: dict[str, float | None] = dict.fromkeys(DRIFT_KEYS, None)
        try:
            family = family_of(dist)
        except ValueError:
            return out
        if previous is None:
            return out
        with th.no_grad():
            now = tuple(p.double() for p in family.params(dist))
            policy.load_state_dict(previous)
            try:
                before = tuple(p.double() for p in family.params(policy.get_distribution(obs)))
            finally:
                policy.load_state_dict(current)
            kl = family.kl(now, before)
        out.update(
            kl_next_mean=float(kl.mean()),
            kl_next_p99=float(th.quantile(kl, 0.99)),
            kl_next_max=float(kl.max()),
        )
        return out


class EntropyScheduleCallback(EntropyMetricsCallback):
    """Sets ``model.policy.min_entropy`` from a `LinearEntropySchedule` per rollout start.

    Usable with any algorithm whose policy is entropy-projected
    ([`ProjectedPolicyMixin`][rl.policies.ProjectedPolicyMixin], e.g.
    ``PPO(ProjectedActorCriticPolicy, env).learn(n, callback=EntropyScheduleCallback(s))``);
    [`PPOInq`][rl.algos.PPOInq] / [`TRPOInq`][rl.algos.TRPOInq] add one per ``learn`` and keep the
    schedule (and the history) on the model, so both survive ``save``/``load``.

    Args:
        schedule: the schedule; ``start=None`` is resolved at the first ``learn`` by
            [`initial_entropy_bound()`][rl.policies.ProjectedPolicyMixin.initial_entropy_bound]
            from the environments' first observations (``Box``: the current Gaussian's entropy;
            gSDE: its smallest entropy over those observations; ``Discrete``, ``MultiDiscrete``,
            ``MultiBinary``: 0.99 times the largest entropy).
        history: see `EntropyMetricsCallback`.
        verbose: SB3 verbosity.
    """

    def __init__(
        self,
        schedule: LinearEntropySchedule,
        history: list[dict[str, Any]] | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(history, verbose)
        self.schedule = schedule

    def _on_training_start(self) -> None:
        policy = self.model.policy
        if not isinstance(policy, ProjectedPolicyMixin):
            raise ValueError(
                "EntropyScheduleCallback needs an entropy-projected policy (ProjectedPolicyMixin, "
                f"e.g. ProjectedActorCriticPolicy), got {type(policy).__name__}"
            )
        if self.schedule.start is None:
            self.schedule.start = policy.initial_entropy_bound(self.model._last_obs)
        per_iteration = self.model.n_steps * self.model.n_envs
        remaining = int(self.locals["total_timesteps"]) - int(self.model.num_timesteps)
        n_iterations = max(1, math.ceil(remaining / per_iteration))
        self.schedule.begin(n_iterations, restart=self.model.num_timesteps == 0)

    def _on_rollout_start(self) -> None:
        super()._on_rollout_start()  # KL of the last update under the bound it was trained with
        self.model.policy.min_entropy = self.schedule.step()
