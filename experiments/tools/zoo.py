r"""Training the entropy-constrained policies with rl-zoo3's ``train``, without a fork.

rl-zoo3 builds the algorithm from ``--algo`` (``ppo`` -> SB3's ``PPO``, ``trpo`` ->
sb3-contrib's ``TRPO``), so [`PPOInq`][rl.algos.PPOInq] / [`TRPOInq`][rl.algos.TRPOInq] themselves
are not used. What they add to PPO/TRPO is (a) the projected policy and (b) the per-iteration
schedule of the bound $\beta$ (Sec. 7), and both can be given in a zoo YAML file:

* ``policy: 'rl.policies.ProjectedActorCriticPolicy'``: rl-zoo3 imports a class path for
  ``policy`` (``get_class_by_name`` when the name contains a dot); ``policy_kwargs`` (a
  ``"dict(...)"`` string it ``eval``-s, or a mapping) may set ``min_entropy``, ``net_arch``, ...
* ``callback: [{experiments.tools.zoo.ZooEntropySchedule: {start: ..., end: ...}}]``: rl-zoo3
  imports each callback class path and calls it with the mapping as keyword arguments, so the kwargs
  must be plain YAML values. [`EntropyScheduleCallback`][rl.callbacks.EntropyScheduleCallback] takes
  a [`LinearEntropySchedule`][rl.callbacks.LinearEntropySchedule] object, which YAML cannot express;
  `ZooEntropySchedule` is that callback with float arguments, resolved at training start.

Example (``configs/zoo/ppo_inq.yml``):

```
python -m rl_zoo3.train --algo ppo --env CartPole-v1 -conf configs/zoo/ppo_inq.yml \
    --gym-packages rl.envs -f logs
```

The saved model loads with plain ``PPO.load`` (``TRPO.load``); its policy is a
``ProjectedActorCriticPolicy`` and ``model.policy.min_entropy`` is the bound of the last iteration.
``--gym-packages rl.envs`` registers ``BitFlip-v0``.
"""

from __future__ import annotations

import math
from typing import Any

from gymnasium import spaces

from projection_layers.functional import gaussian_entropy_log_std
from rl.callbacks import EntropyScheduleCallback, LinearEntropySchedule
from rl.policies import default_entropy_end

__all__ = ["ZooEntropySchedule"]


def _finite_or_none(name: str, value: Any) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite float or null, got {value!r}")
    return float(value)


class ZooEntropySchedule(EntropyScheduleCallback):
    r"""[`EntropyScheduleCallback`][rl.callbacks.EntropyScheduleCallback] with plain arguments, for
    rl-zoo3 YAML files.

    $\beta$ falls linearly once per policy iteration from ``start`` to ``end`` over the
    iterations of the ``learn`` call (the rule of
    [`LinearEntropySchedule`][rl.callbacks.LinearEntropySchedule]), and the ``policy/*`` entropy
    metrics go to SB3's logger (``-tb`` in rl-zoo3). Needs a
    [`ProjectedActorCriticPolicy`][rl.policies.ProjectedActorCriticPolicy].

    Args:
        start: $\beta$ of the first iteration (nats); ``None``: about the initial policy's
            entropy ([`default_entropy_start()`][rl.policies.default_entropy_start]). When training
            continues a saved model (``-i`` in rl-zoo3) the schedule instead starts from the bound
            in force.
        end: $\beta$ of the last iteration; ``None``: from ``end_std_ratio`` if given,
            else [`default_entropy_end()`][rl.policies.default_entropy_end].
        end_std_ratio: ``Box`` actions without gSDE only: end at the entropy of a Gaussian whose
            std is this times the policy's current std in every dimension, in ``(0, 1]``.
        verbose: SB3 verbosity.

    Raises:
        ValueError: for non-finite bounds, both ``end`` and ``end_std_ratio``, or a ratio
            outside ``(0, 1]``; at training start, for a policy that is not projected, a
            ``Discrete`` bound above $\log n$ or ``end_std_ratio`` with ``Discrete``.
    """

    def __init__(
        self,
        start: float | None = None,
        end: float | None = None,
        end_std_ratio: float | None = None,
        verbose: int = 0,
    ) -> None:
        self._start = _finite_or_none("start", start)
        self._end = _finite_or_none("end", end)
        self._end_std_ratio = _finite_or_none("end_std_ratio", end_std_ratio)
        if self._end is not None and self._end_std_ratio is not None:
            raise ValueError("give end or end_std_ratio, not both")
        if self._end_std_ratio is not None and not 0.0 < self._end_std_ratio <= 1.0:
            raise ValueError(f"end_std_ratio must be in (0, 1], got {end_std_ratio}")
        # end is resolved from the policy in _on_training_start
        super().__init__(LinearEntropySchedule(start=self._start, end=0.0), verbose=verbose)

    def _resolve_end(self, policy: Any) -> float:
        if self._end is not None:
            return self._end
        if self._end_std_ratio is not None:
            if not isinstance(policy.action_space, spaces.Box) or getattr(policy, "use_sde", False):
                raise ValueError(
                    "end_std_ratio needs Box actions with a state-independent std (not gSDE), "
                    f"got {type(policy.action_space).__name__}"
                    f"{' with use_sde=True' if getattr(policy, 'use_sde', False) else ''}; "
                    "give end instead"
                )
            log_std = policy.log_std.detach() + math.log(self._end_std_ratio)
            return float(gaussian_entropy_log_std(log_std))
        return default_entropy_end(policy.action_space, getattr(policy, "log_std_init", 0.0))

    def _on_training_start(self) -> None:
        policy = self.model.policy
        if not hasattr(policy, "_check_min_entropy"):
            raise ValueError(
                "ZooEntropySchedule needs policy: 'rl.policies.ProjectedActorCriticPolicy' in the "
                f"zoo YAML, got {type(policy).__name__}"
            )
        self.schedule.end = self._resolve_end(policy)
        policy._check_min_entropy(self.schedule.end)
        if self._start is not None:
            policy._check_min_entropy(self._start)
        if self.model.num_timesteps > 0 and self.schedule.last_value is None:
            self.schedule.last_value = policy.min_entropy  # continue from the bound in force
        super()._on_training_start()
