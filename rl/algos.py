r"""PPO and TRPO with a hard, linearly decreasing entropy bound (Sec. 6-7): ``PPOInq``, ``TRPOInq``.

``PPOInq`` subclasses SB3's ``PPO`` and ``TRPOInq`` sb3-contrib's ``TRPO``, as drop-ins: code
written for them runs with only the class name changed, for every policy, observation and action
space they support. Their aliases ``"MlpPolicy"``, ``"CnnPolicy"`` and ``"MultiInputPolicy"`` are
the projected versions of SB3's three policies
([`ProjectedActorCriticPolicy`][rl.policies.ProjectedActorCriticPolicy],
[`ProjectedActorCriticCnnPolicy`][rl.policies.ProjectedActorCriticCnnPolicy],
[`ProjectedMultiInputActorCriticPolicy`][rl.policies.ProjectedMultiInputActorCriticPolicy]), and
any other ``ActorCriticPolicy`` subclass passed as ``policy`` is made projected by
[`projected_policy_class()`][rl.policies.projected_policy_class] when the model is built
(``model.policy_class`` stays the class given). Every distribution of the policy satisfies
$\mathcal H(\pi(\cdot|s)) \ge \beta$ in every state (Eq. 7), for ``Box`` (also with gSDE),
``Discrete``, ``MultiDiscrete`` and ``MultiBinary`` actions.

Every ``learn`` adds an [`EntropyScheduleCallback`][rl.callbacks.EntropyScheduleCallback] (ahead
of the user's callbacks), which lowers $\beta$ linearly once per iteration from ``entropy_start``
to ``entropy_end`` and logs the ``policy/*`` metrics to SB3's logger (TensorBoard with
``tensorboard_log=...``, in runs named ``PPO_1``, ``TRPO_1``, ... as SB3's).

Example:
    >>> import rl
    >>> model = rl.PPOInq("MlpPolicy", "CartPole-v1", entropy_end=0.1, tensorboard_log="tb")
    >>> model.learn(20_000)
    >>> model.policy.min_entropy          # the bound in force (0.1 after the last iteration)
    >>> model.entropy_history[-1]         # per-iteration metrics, also in TensorBoard

The schedule ([`LinearEntropySchedule`][rl.callbacks.LinearEntropySchedule]) and the history are
attributes of the model, pickled by ``save``; the bound itself is a buffer of the policy, so
``load`` restores both and ``learn(..., reset_num_timesteps=False)`` continues from the bound in
force.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

from gymnasium import spaces
from sb3_contrib import TRPO
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.policies import BasePolicy

from rl.callbacks import EntropyScheduleCallback, LinearEntropySchedule
from rl.distributions import max_entropy
from rl.policies import (
    ProjectedActorCriticCnnPolicy,
    ProjectedActorCriticPolicy,
    ProjectedMultiInputActorCriticPolicy,
    ProjectedPolicyMixin,
    default_entropy_end,
    projected_policy_class,
)

__all__ = ["PPOInq", "TRPOInq"]

_ALIASES: dict[str, type[BasePolicy]] = {
    "MlpPolicy": ProjectedActorCriticPolicy,
    "CnnPolicy": ProjectedActorCriticCnnPolicy,
    "MultiInputPolicy": ProjectedMultiInputActorCriticPolicy,
}


def _chain_callbacks(schedule_cb: BaseCallback, callback: Any) -> BaseCallback:
    if callback is None:  # alone: a CallbackList costs one more call layer per environment step
        return schedule_cb
    if isinstance(callback, list):
        others = [c if isinstance(c, BaseCallback) else ConvertCallback(c) for c in callback]
    elif isinstance(callback, BaseCallback):
        others = [callback]
    else:
        others = [ConvertCallback(callback)]
    return CallbackList([schedule_cb, *others])


class _EntropyScheduleMixin:
    """Shared by PPOInq and TRPOInq: the schedule, its validation and the callback per learn."""

    entropy_start: float | None
    entropy_end: float | None
    entropy_end_iteration: int | None
    entropy_schedule: LinearEntropySchedule | None
    entropy_history: list[dict[str, Any]]
    policy: BasePolicy
    action_space: spaces.Space
    policy_class: type[BasePolicy]
    _strict_start = False  # TRPO: the bound must stay below the largest entropy (_check_bound)

    def __init__(
        self,
        policy: str | type[BasePolicy],
        env: Any,
        *args: Any,
        entropy_start: float | None = None,
        entropy_end: float | None = None,
        entropy_end_iteration: int | None = None,
        **kwargs: Any,
    ) -> None:
        self._init_schedule_args(entropy_start, entropy_end, entropy_end_iteration)
        super().__init__(policy, env, *args, **kwargs)  # type: ignore[call-arg]

    def _init_schedule_args(
        self, entropy_start: float | None, entropy_end: float | None, end_iteration: int | None
    ) -> None:
        for name, value in (("entropy_start", entropy_start), ("entropy_end", entropy_end)):
            if value is not None and (
                not isinstance(value, int | float) or not math.isfinite(value)
            ):
                raise ValueError(f"{name} must be a finite float or None, got {value!r}")
        if end_iteration is not None and (
            isinstance(end_iteration, bool)
            or not isinstance(end_iteration, int)
            or end_iteration < 1
        ):
            raise ValueError(
                f"entropy_end_iteration must be an int >= 1 or None, got {end_iteration!r}"
            )
        self.entropy_start = None if entropy_start is None else float(entropy_start)
        self.entropy_end = None if entropy_end is None else float(entropy_end)
        self.entropy_end_iteration = end_iteration
        self.entropy_schedule = None
        self.entropy_history = []

    def _check_bound(self, name: str, value: float) -> None:
        policy = self.policy
        assert isinstance(policy, ProjectedPolicyMixin)
        try:
            policy._check_min_entropy(value)
        except ValueError as err:
            raise ValueError(str(err).replace("min_entropy", name, 1)) from None
        top = max_entropy(self.action_space)
        if self._strict_start and math.isfinite(top) and value >= top:
            raise ValueError(
                f"{name} must be < {top:.6g}, the largest entropy of {self.action_space}, for "
                f"TRPOInq (allowed range (-inf, {top:.6g})), got {value}: there the projected "
                "policy is uniform whatever its parameters, TRPO's policy gradient vanishes and "
                "its step size divides by zero"
            )

    def _setup_model(self) -> None:
        # the policy is built from the projected version of the class given, which stays
        # policy_class (as SB3 keeps it, and as save pickles it)
        policy_class = self.policy_class
        self.policy_class = projected_policy_class(policy_class)
        try:
            super()._setup_model()  # type: ignore[misc]
        finally:
            self.policy_class = policy_class
        policy = self.policy
        assert isinstance(policy, ProjectedPolicyMixin)
        if self.entropy_schedule is None:
            end = self.entropy_end
            if end is None:
                end = default_entropy_end(self.action_space, getattr(policy, "log_std_init", 0.0))
            start = self.entropy_start
            if start is None:  # gSDE: None, resolved from the first observations by learn
                start = policy.initial_entropy_bound()
            if start is not None:
                self._check_bound("entropy_start", start)
            self._check_bound("entropy_end", end)
            self.entropy_schedule = LinearEntropySchedule(
                start=start, end=end, end_iteration=self.entropy_end_iteration
            )
        schedule = self.entropy_schedule
        if schedule.last_value is None and schedule.start is not None:
            policy.min_entropy = schedule.start

    def _maybe_recommend_cpu(self, mlp_class_name: str = "ActorCriticPolicy") -> None:
        # SB3 warns for its MlpPolicy on a GPU, recognised by the class name
        if (
            self.policy_class is ProjectedActorCriticPolicy
            and mlp_class_name == "ActorCriticPolicy"
        ):
            mlp_class_name = ProjectedActorCriticPolicy.__name__
        super()._maybe_recommend_cpu(mlp_class_name)  # type: ignore[misc]

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_entropy_callback"]  # type: ignore[misc]

    def _schedule_callback(self, callback: Any) -> BaseCallback:
        assert self.entropy_schedule is not None
        cb = EntropyScheduleCallback(self.entropy_schedule, history=self.entropy_history)
        self._entropy_callback = cb
        return _chain_callbacks(cb, callback)


class PPOInq(_EntropyScheduleMixin, PPO):
    r"""PPO with the hard entropy constraint of Eq. 7 and a linearly decreasing bound (Sec. 7).

    Takes every argument of SB3's ``PPO`` plus the three below, and behaves as ``PPO`` otherwise
    (``tb_log_name`` ``"PPO"``, ``save``/``load``, ``set_env``, vectorised and normalised
    environments, ``predict``, the warning for an ``MlpPolicy`` on a GPU).

    Args:
        policy: ``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"`` (the projected versions
            of SB3's policies) or any ``ActorCriticPolicy`` subclass, made projected by
            [`projected_policy_class()`][rl.policies.projected_policy_class].
        env: the environment (``Box``, ``Discrete``, ``MultiDiscrete`` or ``MultiBinary``
            actions) or its id.
        *args: positional arguments of ``PPO``.
        entropy_start: $\beta$ of the first iteration, in nats; ``None`` (default): just below
            the entropy of the initial policy,
            [`ProjectedPolicyMixin.initial_entropy_bound()`][rl.policies.ProjectedPolicyMixin.initial_entropy_bound]:
            $0.99$ times the largest entropy for ``Discrete`` ($0.99 \log n$), ``MultiDiscrete``
            ($0.99\sum_g \log n_g$) and ``MultiBinary`` ($0.99\,n\log 2$); the initial Gaussian's
            entropy for ``Box`` (1.419 per dimension with ``log_std_init=0``); with gSDE, whose
            std depends on the state, the smallest entropy of the initial policy over the
            environments' first observations, resolved when the first ``learn`` starts
            (``entropy_schedule.start`` is ``None`` until then).
        entropy_end: $\beta$ of the last iteration; ``None`` (default):
            [`default_entropy_end()`][rl.policies.default_entropy_end] (0 for ``Discrete``,
            ``MultiDiscrete`` and ``MultiBinary``, i.e. the constraint is released at the end;
            for ``Box``, also with gSDE, the entropy of a std a tenth of ``exp(log_std_init)``).
        entropy_end_iteration: reach ``entropy_end`` after this many iterations and keep it;
            ``None`` (default): at the last iteration of each ``learn`` call.
        **kwargs: keyword arguments of ``PPO``, ``use_sde=True`` included
            (``policy_kwargs={"squash_output": True}`` is rejected, see
            [`rl.distributions`][rl.distributions]).

    Raises:
        ValueError: for an unsupported action space, ``squash_output=True``, a policy that is
            not an ``ActorCriticPolicy`` (or lacks what
            [`ProjectedPolicyMixin`][rl.policies.ProjectedPolicyMixin] needs), or bounds out of
            range (at most the largest entropy of the action space).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = dict(_ALIASES)

    def learn(  # type: ignore[override]
        self,
        total_timesteps: int,
        callback: Any = None,
        log_interval: int = 1,
        tb_log_name: str = "PPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> PPOInq:
        """SB3's ``learn`` with the entropy schedule callback in front of ``callback``."""
        return super().learn(
            total_timesteps,
            callback=self._schedule_callback(callback),
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )


class TRPOInq(_EntropyScheduleMixin, TRPO):
    r"""TRPO (sb3-contrib) with the hard entropy constraint of Eq. 7 and a linear schedule.

    Same extra arguments, defaults and drop-in behaviour as `PPOInq` (``tb_log_name``
    ``"TRPO"``). For ``Discrete``, ``MultiDiscrete`` and ``MultiBinary`` the bounds must be
    strictly below the largest entropy of the space (there the projected policy is uniform for
    all parameters, the policy gradient is zero and TRPO's step size is undefined).

    Args:
        policy: as for `PPOInq`.
        env: the environment or its id.
        *args: positional arguments of ``TRPO``.
        entropy_start: see `PPOInq`.
        entropy_end: see `PPOInq`.
        **kwargs: keyword arguments of ``TRPO`` (``use_sde=True`` included).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = dict(_ALIASES)
    _strict_start = True

    def learn(  # type: ignore[override]
        self,
        total_timesteps: int,
        callback: Any = None,
        log_interval: int = 1,
        tb_log_name: str = "TRPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> TRPOInq:
        """sb3-contrib's ``learn`` with the entropy schedule callback in front of ``callback``."""
        return super().learn(
            total_timesteps,
            callback=self._schedule_callback(callback),
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
