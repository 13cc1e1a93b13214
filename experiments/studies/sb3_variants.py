r"""The five SB3 variants of Sec. 7, built and trained one way for every study and benchmark.

* ``TRPO`` / ``PPO``: sb3-contrib's TRPO and SB3's PPO with their usual policies;
* ``TRPO-Inq`` / ``PPO-Inq``: [`TRPOInq`][rl.algos.TRPOInq] / [`PPOInq`][rl.algos.PPOInq], the hard
  constraint $\mathcal H(\pi(\cdot|s)) \ge \beta$ (Eq. 7) with $\beta$ falling linearly once per
  iteration;
* ``PPO-BonusEnt``: PPO with an entropy bonus (``ent_coef``) instead of a constraint.

Each variant is described by a `Variant` (its base algorithm, whether it is bounded, whether it
has an entropy bonus); `variant()` looks one up by name. `make_variant()` builds the model,
`train_variant()` trains it and returns the per-iteration record that the studies store
(`history_lists()`); `train_run()` does the same with checkpoints, so that a long run cut off
half-way continues where it stopped.
"""

from __future__ import annotations

import copy
import functools
import inspect
import json
import math
import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

__all__ = [
    "ALGOS",
    "CHECKPOINT_ITERATIONS",
    "VARIANTS",
    "VARIANT_NAMES",
    "drift_rows",
    "ppo_proj_kl_bound",
    "worst_iteration",
    "TrainedRun",
    "Variant",
    "check_base_kwargs",
    "final_value",
    "history_lists",
    "make_variant",
    "policy_kwargs_from_config",
    "train_run",
    "train_variant",
    "variant",
    "variant_kwargs",
]


@dataclass(frozen=True)
class Variant:
    """One of the five variants of Sec. 7, or ``PPO-Proj``.

    Attributes:
        name: its label, e.g. ``"PPO-Inq"``.
        base: the base algorithm, whose keyword arguments it takes: ``"trpo"`` or ``"ppo"``.
        bounded: whether it enforces the hard entropy bound (the ``-Inq`` variants and
            ``PPO-Proj``).
        entropy_bonus: whether it adds an entropy bonus to the loss (``PPO-BonusEnt``).
        trust_region: whether its update goes through the per-state trust-region projection
            ([`PPOProj`][rl.ppo_proj.PPOProj]).
    """

    name: str
    base: Literal["trpo", "ppo"]
    bounded: bool = False
    entropy_bonus: bool = False
    trust_region: bool = False

    @property
    def baseline(self) -> str | None:
        """The unbounded variant a bounded one is judged against (``"PPO"`` for ``"PPO-Inq"``);
        ``None`` for the unbounded variants."""
        return self.base.upper() if self.bounded else None

    @property
    def baselines(self) -> tuple[str, ...]:
        """Every variant a bounded one is judged against: its `baseline`, and for
        ``PPO-Proj`` also ``PPO-Inq`` (the same entropy bound without the trust region)."""
        if not self.bounded:
            return ()
        base = self.base.upper()
        return (base, f"{base}-Inq") if self.trust_region else (base,)


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("TRPO", "trpo"),
        Variant("TRPO-Inq", "trpo", bounded=True),
        Variant("PPO", "ppo"),
        Variant("PPO-Inq", "ppo", bounded=True),
        Variant("PPO-BonusEnt", "ppo", entropy_bonus=True),
        Variant("PPO-Proj", "ppo", bounded=True, trust_region=True),
    )
}
"""Variant name -> its description: the paper's five in its order, then ``PPO-Proj``."""

ALGOS: tuple[str, ...] = tuple(n for n, v in VARIANTS.items() if not v.trust_region)
"""The names of the five variants of Sec. 7, in the paper's order (the studies' default)."""

VARIANT_NAMES: tuple[str, ...] = tuple(VARIANTS)
"""Every variant a study can run: `ALGOS` and ``PPO-Proj``."""

_ACTIVATIONS = ("tanh", "relu", "elu", "leaky_relu")


def variant(algo: str) -> Variant:
    """The description of the variant named ``algo``.

    Raises:
        ValueError: for a name not in `VARIANT_NAMES`.
    """
    if algo not in VARIANTS:
        raise ValueError(f"algo must be one of {list(VARIANT_NAMES)}, got {algo!r}")
    return VARIANTS[algo]


def variant_kwargs(
    algo: str, kwargs: dict[str, Any] | None, bonus_ent_coef: float = 0.01
) -> dict[str, Any]:
    """The base class's keyword arguments of a variant (a copy of ``kwargs``): ``PPO-BonusEnt``
    gets ``ent_coef = bonus_ent_coef``, the others ``kwargs`` as they are.

    Raises:
        ValueError: for a name not in `ALGOS`.
    """
    spec = variant(algo)
    kw = copy.deepcopy(kwargs or {})
    if spec.entropy_bonus:
        kw["ent_coef"] = bonus_ent_coef
    return kw


_SET_BY_MAKE_VARIANT = frozenset({"self", "policy", "env", "seed", "device", "verbose"})


@functools.cache
def _allowed_kwargs(base: str) -> tuple[frozenset[str], frozenset[str]]:
    """The keyword arguments a config may give the base class of ``base`` (its constructor's,
    less what `make_variant()` sets, plus ``n_envs``) and its policy (``ActorCriticPolicy``'s,
    less the spaces and the schedule that SB3 passes)."""
    from sb3_contrib import TRPO
    from stable_baselines3 import PPO
    from stable_baselines3.common.policies import ActorCriticPolicy

    cls = TRPO if base == "trpo" else PPO
    names = set(inspect.signature(cls.__init__).parameters) - _SET_BY_MAKE_VARIANT
    names = (names - {"_init_setup_model"}) | {"n_envs"}
    policy = set(inspect.signature(ActorCriticPolicy.__init__).parameters)
    policy -= {"self", "observation_space", "action_space", "lr_schedule"}
    return frozenset(names), frozenset(policy)


def check_base_kwargs(base: str, kwargs: dict[str, Any], where: str) -> None:
    """Checks the keys of a config's keyword arguments for a base algorithm before any run
    starts, so that a typo (``n_stepz``) fails at once instead of in every run.

    Args:
        base: ``"trpo"`` or ``"ppo"``.
        kwargs: the keyword arguments, possibly with ``policy_kwargs``.
        where: the config key they come from, for the message (e.g. ``"trpo"``).

    Raises:
        ValueError: naming the unknown key and the allowed ones.
    """
    allowed, policy_allowed = _allowed_kwargs(base)
    cls = "sb3_contrib.TRPO" if base == "trpo" else "stable_baselines3.PPO"
    for key in kwargs:
        if key not in allowed:
            raise ValueError(
                f"{where}.{key} is not a keyword argument of {cls}; allowed: "
                f"{', '.join(sorted(allowed))}"
            )
    policy_kwargs = kwargs.get("policy_kwargs") or {}
    if not isinstance(policy_kwargs, dict):
        raise ValueError(f"{where}.policy_kwargs must be a mapping, got {policy_kwargs!r}")
    for key in policy_kwargs:
        if key not in policy_allowed:
            raise ValueError(
                f"{where}.policy_kwargs.{key} is not a keyword argument of SB3's "
                f"ActorCriticPolicy; allowed: {', '.join(sorted(policy_allowed))}"
            )


def policy_kwargs_from_config(raw: dict[str, Any] | None) -> dict[str, Any]:
    """``policy_kwargs`` as a YAML config can give them: ``activation_fn`` as a name
    (``"tanh"``, ``"relu"``, ``"elu"``, ``"leaky_relu"``) becomes the ``torch.nn`` class.

    Raises:
        ValueError: for an unknown activation name.
    """
    import torch.nn as nn

    kwargs = dict(raw or {})
    act = kwargs.get("activation_fn")
    if isinstance(act, str):
        table = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU}
        if act not in table:
            raise ValueError(
                f"policy_kwargs.activation_fn must be one of {_ACTIVATIONS}, got {act!r}"
            )
        kwargs["activation_fn"] = table[act]
    return kwargs


def make_variant(
    algo: str,
    env: Any,
    *,
    seed: int,
    kwargs: dict[str, Any] | None = None,
    bonus_ent_coef: float = 0.01,
    inq_kwargs: dict[str, Any] | None = None,
    policy: Any = "MlpPolicy",
    proj_kwargs: dict[str, Any] | None = None,
) -> Any:
    """The untrained model of one variant, on CPU.

    Args:
        algo: one of `ALGOS`.
        env: a vectorised environment or a gymnasium id.
        seed: the model's seed.
        kwargs: keyword arguments of the base class (``PPO`` or ``TRPO``), e.g. from a config;
            ``policy_kwargs`` may name ``activation_fn`` as a string; ``n_envs`` is ignored
            (it belongs to the environment).
        bonus_ent_coef: ``ent_coef`` of ``PPO-BonusEnt``.
        inq_kwargs: extra keyword arguments of the bounded variants only (``entropy_start``,
            ``entropy_end``, ...); a ``policy_kwargs`` entry in it is merged into the policy's.
        proj_kwargs: extra keyword arguments of ``PPO-Proj`` only (``kl_bound``,
            ``trust_region_coeff``, ...). Its ``clip_range`` is ``None`` (the projection bounds
            the step) unless given here.
        policy: the policy (alias or class).

    Returns:
        A ``TRPO``, ``PPO``, [`TRPOInq`][rl.algos.TRPOInq], [`PPOInq`][rl.algos.PPOInq] or
        [`PPOProj`][rl.ppo_proj.PPOProj].
    """
    from sb3_contrib import TRPO
    from stable_baselines3 import PPO

    import rl

    spec = variant(algo)
    kw = variant_kwargs(algo, kwargs, bonus_ent_coef)
    kw.pop("n_envs", None)
    kw["policy_kwargs"] = policy_kwargs_from_config(kw.get("policy_kwargs"))
    if spec.bounded:
        extra = copy.deepcopy(inq_kwargs or {})
        kw["policy_kwargs"].update(extra.pop("policy_kwargs", {}))
        kw.update(extra)
    if spec.trust_region:
        kw["clip_range"] = None
        kw.update(copy.deepcopy(proj_kwargs or {}))
        return rl.PPOProj(policy, env, seed=seed, device="cpu", verbose=0, **kw)
    classes = {("trpo", False): TRPO, ("trpo", True): rl.TRPOInq}
    classes |= {("ppo", False): PPO, ("ppo", True): rl.PPOInq}
    cls = classes[(spec.base, spec.bounded)]
    return cls(policy, env, seed=seed, device="cpu", verbose=0, **kw)


CHECKPOINT_ITERATIONS = 10
"""Policy iterations between two checkpoints of `train_run()` (20k steps at the MuJoCo
settings: well under a minute of lost work per interrupted run, for a save of a few
milliseconds)."""

_CHECKPOINT_META = "checkpoint.json"


@dataclass
class TrainedRun:
    """What `train_run()` returns.

    Attributes:
        model: the trained model (after a resume, the one loaded from the checkpoint).
        history: one dict per policy iteration (see
            [`EntropyMetricsCallback`][rl.callbacks.EntropyMetricsCallback]).
        resumed_at: the timesteps at which the run continued from a checkpoint (empty for a
            run that was never interrupted).
        timesteps_trained: environment steps of this call (all of them without a resume).
    """

    model: Any
    history: list[dict[str, Any]]
    resumed_at: list[int] = field(default_factory=list)
    timesteps_trained: int = 0


def train_variant(model: Any, total_timesteps: int, writer: Any = None) -> list[dict[str, Any]]:
    """Trains ``model`` in one ``learn`` call and returns its per-iteration metrics.

    Args:
        model: from `make_variant()`.
        total_timesteps: environment steps.
        writer: TensorBoard ``SummaryWriter`` or None; SB3's logger (``train/*``, ``rollout/*``,
            ``policy/*``) then writes TensorBoard events into its directory.

    Returns:
        One dict per policy iteration (see
        [`EntropyMetricsCallback`][rl.callbacks.EntropyMetricsCallback]).
    """
    return train_run(model, total_timesteps, writer).history


def train_run(
    model: Any,
    total_timesteps: int,
    writer: Any = None,
    checkpoint_dir: str | os.PathLike | None = None,
    checkpoint_iterations: int = CHECKPOINT_ITERATIONS,
) -> TrainedRun:
    """Trains ``model`` for ``total_timesteps`` steps, with checkpoints if ``checkpoint_dir``
    is given.

    Without ``checkpoint_dir``: one ``learn`` call. With it, ``learn`` is called for
    ``checkpoint_iterations`` policy iterations at a time (``reset_num_timesteps=False``), and
    after each call the model (optimiser, entropy schedule and history included), the
    ``VecNormalize`` statistics and the metrics so far are saved there. The pieces add up to the
    same training as one call: the ``-Inq`` schedule is pinned to the iteration count of the
    whole run (``entropy_end_iteration``), and the same seed gives the same parameters and
    metrics (tested). Called again with a folder that holds a checkpoint, it loads it in place
    of ``model`` and trains the remaining steps. The resumed part starts new episodes (the one in
    progress at the checkpoint is not counted) and is seeded with the model's seed plus the
    checkpoint's timesteps, so it is reproducible but not the run that the interruption cut off.

    Args:
        model: from `make_variant()`, on the environment to train on.
        total_timesteps: environment steps of the whole run, ``>= 1``.
        writer: TensorBoard ``SummaryWriter`` or None; SB3's logger (``train/*``, ``rollout/*``,
            ``policy/*``) then writes TensorBoard events into its directory.
        checkpoint_dir: folder of this run's checkpoint (created if missing), or ``None``.
        checkpoint_iterations: policy iterations between checkpoints, ``>= 1``.

    Returns:
        The model, its per-iteration metrics and where it was resumed.

    Raises:
        ValueError: for ``total_timesteps < 1``, ``checkpoint_iterations < 1``, or a checkpoint
            further on than ``total_timesteps`` (a different run's).
    """
    from stable_baselines3.common.logger import configure

    from rl.callbacks import EntropyMetricsCallback

    if total_timesteps < 1:
        raise ValueError(f"total_timesteps must be >= 1, got {total_timesteps}")
    if checkpoint_iterations < 1:
        raise ValueError(f"checkpoint_iterations must be >= 1, got {checkpoint_iterations}")
    inq = hasattr(model, "entropy_history")  # the -Inq variants record their own metrics
    history: list[dict[str, Any]] = model.entropy_history if inq else []
    resumed_at: list[int] = []
    ckpt = None if checkpoint_dir is None else Path(checkpoint_dir)
    if ckpt is not None and (ckpt / _CHECKPOINT_META).is_file():
        model, history, resumed_at = _load_checkpoint(model, ckpt, total_timesteps)
    start_timesteps = int(model.num_timesteps)
    if writer is not None:
        model.set_logger(configure(writer.log_dir, ["tensorboard"]))

    def learn(steps: int, reset: bool) -> None:
        callback = None if inq else EntropyMetricsCallback(history=history)
        model.learn(steps, callback=callback, reset_num_timesteps=reset)

    if ckpt is None:
        learn(total_timesteps, reset=True)
    else:
        per_iteration = model.n_steps * model.n_envs
        schedule = getattr(model, "entropy_schedule", None)
        if schedule is not None and schedule.end_iteration is None:
            # what one learn call of the whole run would do: end at its last iteration
            schedule.end_iteration = math.ceil(total_timesteps / per_iteration)
        piece = checkpoint_iterations * per_iteration
        while model.num_timesteps < total_timesteps:
            learn(min(piece, total_timesteps - model.num_timesteps), reset=False)
            if model.num_timesteps < total_timesteps:
                _save_checkpoint(model, ckpt, history, resumed_at)
    return TrainedRun(model, history, resumed_at, int(model.num_timesteps) - start_timesteps)


def _save_checkpoint(
    model: Any, ckpt: Path, history: list[dict[str, Any]], resumed_at: list[int]
) -> None:
    """Writes the model and ``VecNormalize`` files under names with the timesteps, then the
    metadata that names them (atomically), then removes older files: a crash at any point leaves
    a complete checkpoint."""
    ckpt.mkdir(parents=True, exist_ok=True)
    steps = int(model.num_timesteps)
    names = {"model": f"model_{steps}.zip"}
    model.save(ckpt / names["model"])
    vec = model.get_vec_normalize_env()
    if vec is not None:
        names["vecnormalize"] = f"vecnormalize_{steps}.pkl"
        vec.save(str(ckpt / names["vecnormalize"]))
    meta = {"timesteps": steps, **names, "history": history, "resumed_at": resumed_at}
    tmp = ckpt / f".{_CHECKPOINT_META}.tmp"
    tmp.write_text(json.dumps(meta), encoding="utf-8")
    os.replace(tmp, ckpt / _CHECKPOINT_META)
    for path in ckpt.iterdir():
        if path.name not in (_CHECKPOINT_META, *names.values()):
            path.unlink()


def _load_checkpoint(
    model: Any, ckpt: Path, total_timesteps: int
) -> tuple[Any, list[dict[str, Any]], list[int]]:
    """The model of the checkpoint (on ``model``'s environment, its ``VecNormalize`` statistics
    restored, new episodes, reseeded), its metrics, and the resume timesteps with this one."""
    meta = json.loads((ckpt / _CHECKPOINT_META).read_text(encoding="utf-8"))
    steps = int(meta["timesteps"])
    if steps > total_timesteps:
        raise ValueError(
            f"the checkpoint in {ckpt} is at {steps} timesteps, beyond total_timesteps="
            f"{total_timesteps}: it belongs to another run; remove it to start again"
        )
    env = model.get_env()
    loaded = type(model).load(ckpt / meta["model"], env=env, device=model.device)
    vec = loaded.get_vec_normalize_env()
    if vec is not None and "vecnormalize" in meta:
        with open(ckpt / meta["vecnormalize"], "rb") as f:
            saved = pickle.load(f)  # noqa: S301 - our own file, written by _save_checkpoint
        vec.obs_rms, vec.ret_rms = saved.obs_rms, saved.ret_rms
    loaded._last_obs = None  # the environment is new: the next learn resets it
    loaded.set_random_seed((0 if loaded.seed is None else loaded.seed) + steps)
    history = loaded.entropy_history if hasattr(loaded, "entropy_history") else meta["history"]
    return loaded, history, [*meta["resumed_at"], steps]


def history_lists(history: list[dict[str, Any]], keys: tuple[str, ...]) -> dict[str, list]:
    """Per-iteration lists of ``history``'s entries (``None`` becomes NaN): ``timesteps`` and,
    for each of ``keys``, one list (``return_mean`` is stored as ``return``)."""
    out: dict[str, list] = {"timesteps": [int(h["timesteps"]) for h in history]}
    for key in keys:
        name = "return" if key == "return_mean" else key
        out[name] = [math.nan if h.get(key) is None else float(h[key]) for h in history]
    return out


def final_value(curve: list[float], window: int) -> float:
    """Mean of the last ``window`` finite values of a per-iteration curve (NaN if none)."""
    tail = [v for v in curve[-window:] if not math.isnan(v)]
    return sum(tail) / len(tail) if tail else math.nan


def ppo_proj_kl_bound(proj_kwargs: dict[str, Any]) -> float:
    """``PPO-Proj``'s ``kl_bound`` with these extra keyword arguments: theirs, else
    [`PPOProj`][rl.ppo_proj.PPOProj]'s default."""
    from rl.ppo_proj import PPOProj

    default = inspect.signature(PPOProj.__init__).parameters["kl_bound"].default
    return float(proj_kwargs.get("kl_bound", default))


def worst_iteration(results: list[dict[str, Any]], key: str, scale: float = 1.0) -> list[float]:
    """Per run, the largest finite value of its per-iteration list ``key``, over ``scale``
    (NaN for a run without one)."""
    out = []
    for r in results:
        values = [v for v in r.get(key, []) if not math.isnan(v)]
        out.append(max(values) / scale if values else math.nan)
    return out


def drift_rows(groups: dict[str, list[dict[str, Any]]], eps: float) -> list[list[str]]:
    """Rows ``[label, mean, 99th percentile, max]`` of a drift table: for each group of runs,
    each run's worst iteration of the drift (``kl_next_mean``, ``_p99``, ``_max``; see
    [`EntropyMetricsCallback`][rl.callbacks.EntropyMetricsCallback]) as multiples of ``eps``,
    joined per seed (``0.41 / 0.52 / 0.38``); groups whose runs have no drift record are left
    out."""
    from rl.callbacks import DRIFT_KEYS

    rows = []
    for label, results in groups.items():
        cells = [worst_iteration(results, key, eps) for key in DRIFT_KEYS]
        if results and not all(math.isnan(v) for v in cells[-1]):
            rows.append([label, *(" / ".join(f"{v:.2f}" for v in c) for c in cells)])
    return rows
