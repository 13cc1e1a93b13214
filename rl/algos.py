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
(``model.policy_class`` is then that projected subclass, so that a saved model loads into plain
``PPO``/``TRPO`` as well). Every distribution of the policy satisfies
$\mathcal H(\pi(\cdot|s)) \ge \beta$ in every state (Eq. 7), for ``Box`` (also with gSDE),
``Discrete``, ``MultiDiscrete`` and ``MultiBinary`` actions.

Every ``learn`` adds an [`EntropyScheduleCallback`][rl.callbacks.EntropyScheduleCallback] (ahead
of the user's callbacks), which lowers $\beta$ linearly once per iteration from ``entropy_start``
to ``entropy_end`` and logs the ``policy/*`` metrics to SB3's logger (TensorBoard with
``tensorboard_log=...``, in runs named ``PPO_1``, ``TRPO_1``, ... as SB3's).

Examples:
    >>> import rl
    >>> model = rl.PPOInq("MlpPolicy", "CartPole-v1", entropy_end=0.1, tensorboard_log="tb")
    >>> model.learn(20_000)
    >>> model.policy.min_entropy          # the bound in force (0.1 after the last iteration)
    >>> model.entropy_history[-1]         # per-iteration metrics, also in TensorBoard

The schedule ([`LinearEntropySchedule`][rl.callbacks.LinearEntropySchedule]) and the history are
attributes of the model, pickled by ``save``; the bound itself is a buffer of the policy, so
``load`` restores both and ``learn(..., reset_num_timesteps=False)`` continues from the bound in
force. ``load`` also reads a zip saved by plain ``PPO``/``TRPO`` (to fine-tune a pretrained model
with the bound): its weights load as they are and the schedule is the default one, its start
resolved by the first ``learn`` from the loaded policy (or given: ``load(path,
entropy_start=...)``).
"""

from __future__ import annotations

import math
import warnings
from typing import Any, ClassVar

from gymnasium import spaces
from sb3_contrib import TRPO
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, ConvertCallback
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


def _with_schedule(schedule_cb: BaseCallback, callback: Any) -> list[BaseCallback]:
    """The callbacks of a ``learn`` call: the schedule first, then the user's, as a list that SB3's
    ``learn`` turns into a ``CallbackList`` (a bare callable is wrapped as SB3 wraps it)."""
    if callback is None:
        return [schedule_cb]
    if isinstance(callback, list):
        return [schedule_cb, *callback]
    if not isinstance(callback, BaseCallback):
        callback = ConvertCallback(callback)
    return [schedule_cb, callback]


def _keep_bound_when_absent(
    module: Any, state_dict: dict[str, Any], prefix: str, *args: Any
) -> None:
    # a state dict saved by plain PPO/TRPO has no bound: keep the one in force (load_state_dict
    # pre-hook of the policy's projection layer)
    state_dict.setdefault(prefix + "_min_entropy", module._min_entropy.detach().clone())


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
        # SB3's load builds the model without its setup, then sets the saved attributes
        self._loading = not kwargs.get("_init_setup_model", True)
        self._iteration: int | None = None  # policy iteration of the learn call running
        self._log_interval: int | None = None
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
        # SB3's _setup_model builds self.policy_class, set by the constructor or, in load, from
        # the zip (a plain PPO's class there): the one place to make it the projected class
        self.policy_class = projected_policy_class(self.policy_class)
        super()._setup_model()  # type: ignore[misc]
        policy = self.policy
        assert isinstance(policy, ProjectedPolicyMixin)
        policy.action_projection.register_load_state_dict_pre_hook(_keep_bound_when_absent)
        if self.entropy_schedule is None:  # built here, or loaded from a plain PPO/TRPO zip
            end = self.entropy_end
            if end is None:
                end = default_entropy_end(self.action_space, getattr(policy, "log_std_init", 0.0))
            start = self.entropy_start
            # None: resolved by the first learn, from the first observations (gSDE) or, for a
            # loaded model, from the policy whose weights load sets after this
            if start is None and not self._loading:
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
        self._loading = False
        self._warn_mlp_on_gpu()

    def _warn_mlp_on_gpu(self) -> None:
        # SB3's own warning recognises its MlpPolicy by the class name, which the projected
        # class does not have
        if self.device.type != "cpu" and (  # type: ignore[attr-defined]
            projected_policy_class(self.policy_class) is ProjectedActorCriticPolicy
        ):
            warnings.warn(
                f"You are trying to run {type(self).__name__} on the GPU, but it is primarily "
                "intended to run on the CPU when not using a CNN policy (you are using an "
                "MlpPolicy). You can pass `device='cpu'` to force using the CPU.",
                UserWarning,
                stacklevel=3,
            )

    def _excluded_save_params(self) -> list[str]:
        transient = ["_entropy_callback", "_loading", "_iteration", "_log_interval"]
        return [*super()._excluded_save_params(), *transient]  # type: ignore[misc]

    def _learn_with_schedule(
        self, learn: Any, total_timesteps: int, callback: Any, log_interval: int | None, **kw: Any
    ) -> Any:
        """The base class's ``learn`` with the entropy schedule callback in front of ``callback``;
        each iteration's log is written after its update (see `train`)."""
        assert self.entropy_schedule is not None
        cb = EntropyScheduleCallback(self.entropy_schedule, history=self.entropy_history)
        self._entropy_callback = cb
        self._iteration, self._log_interval = 0, log_interval
        try:
            return learn(
                total_timesteps, callback=_with_schedule(cb, callback), log_interval=None, **kw
            )
        finally:
            self._iteration = self._log_interval = None

    def _policy_update(self) -> None:
        """One policy iteration's update: the base class's ``train`` (a subclass with its own
        update overrides this, and keeps the logging of `train`)."""
        super().train()  # type: ignore[misc]

    def train(self) -> None:
        """The iteration's update, then its log: SB3 writes it between the rollout and the
        update; here it follows the update, so that it holds the KL between the policy before
        and after it (``policy/kl_old_new``) and the update's own ``train/*`` values."""
        self._policy_update()
        if self._iteration is None:  # outside learn
            return
        self._iteration += 1
        self._entropy_callback.end_update()
        if self._log_interval is not None and self._iteration % self._log_interval == 0:
            self.dump_logs(self._iteration)  # type: ignore[attr-defined]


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
            range: at most [`max_bound()`][rl.distributions.max_bound] of the action space, its
            largest entropy for the finite spaces and, for ``Box``, the largest entropy of a
            float32 Gaussian whose variance stays finite (43.48 per dimension).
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
        return self._learn_with_schedule(
            super().learn,
            total_timesteps,
            callback,
            log_interval,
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
        return self._learn_with_schedule(
            super().learn,
            total_timesteps,
            callback,
            log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
