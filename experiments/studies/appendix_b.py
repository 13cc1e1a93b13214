r"""Appendix B: hard entropy constraints for TRPO and PPO on continuous-action MuJoCo tasks.

Five variants (Sec. 7) on the gymnasium MuJoCo v5 tasks Hopper, Walker2d, HalfCheetah and Ant,
11 seeds each in the paper's setting (Fig. 4):

* ``TRPO`` / ``PPO``: sb3-contrib's TRPO and SB3's PPO with their usual Gaussian policy;
* ``TRPO-Inq`` / ``PPO-Inq``: [`TRPOInq`][rl.algos.TRPOInq] / [`PPOInq`][rl.algos.PPOInq], the same
  algorithms with the hard constraint $\mathcal H(\pi(\cdot|s)) \ge \beta$ (Eq. 7, Prop. 2 applied
  to the state-independent diagonal covariance), $\beta$ decreasing linearly once per iteration from
  the initial policy's entropy $\mathcal H_0$ to $\mathcal H_0 + d
  \log(\text{entropy\_end\_std\_ratio})$ (a std ``ratio`` times the initial one in each of the ``d``
  action dimensions);
* ``PPO-BonusEnt``: PPO with an entropy bonus ``ent_coef = bonus_ent_coef`` instead of a
  constraint.

Hyper-parameters (defaults of `Config`, repeated in ``configs/appendix_b.yaml``) are
rl-zoo3 2.9's MuJoCo settings, read from the installed ``rl_zoo3/hyperparams/*.yml``:

* TRPO, ``trpo.yml`` entry ``Ant-v4: &mujoco-defaults`` (``<<: *pybullet-defaults``), which
  ``Hopper-v4``, ``Walker2d-v4`` and ``HalfCheetah-v4`` (plus ``target_kl: 0.04``) reuse:
  ``normalize: true, n_envs: 2, n_steps: 1024, batch_size: 128, gamma: 0.99, gae_lambda: 0.95,
  sub_sampling_factor: 1, cg_max_steps: 25, cg_damping: 0.1, n_critic_updates: 20,
  learning_rate: 1e-3``.
* PPO, ``ppo.yml`` entry ``Ant-v4: &mujoco-defaults`` (``normalize: true``, all else SB3's PPO
  defaults: ``n_steps: 2048, batch_size: 64, n_epochs: 10, learning_rate: 3e-4, gamma: 0.99,
  gae_lambda: 0.95, clip_range: 0.2, ent_coef: 0.0``, the setting of the PPO paper for MuJoCo).
  The zoo's per-task tuned PPO entries (``Hopper-v4`` etc.) are not used: each has its own
  entropy bonus and ``log_std_init=-2``, which would make the entropy treatment differ between
  tasks and variants, the very thing this experiment compares. Both families then collect 2048
  steps per iteration (1024 x 2 environments for TRPO), so the curves share the x axis.

Observations and rewards are normalised with ``VecNormalize`` (``normalize: true``); the returns
reported are the raw episode returns (``Monitor`` sits below ``VecNormalize``), of the
stochastic training policy, averaged over the episodes that ended during each iteration.

One run per (task, variant, seed). The report draws, per task, the average return per iteration
(mean +/- std over seeds; top row) and the policy entropy of the first seed's run per variant
(bottom row; dashed: the bound of the ``-Inq`` variants), as ``appendix_b.png``, and tabulates
the final return (mean return over the last ``final_window`` iterations, then mean +/- std over
seeds) as ``appendix_b.md``. With a TensorBoard writer each run also saves its model and
``VecNormalize`` statistics beside its logs (``<out>/tb/<id>/model.zip`` and
``vecnormalize.pkl``; see [`visualize`][experiments.tools.visualize]).

    python -m experiments configs/appendix_b.yaml --workers 2

A run checkpoints itself every ten policy iterations under ``<out>/checkpoints/<id>/``: stopped
half-way (Ctrl-C, a lost machine), the same command continues it from its last checkpoint, and
its record lists the timesteps where it did (``resumed_at``).

The module reads top to bottom: config, runs, training, then the report (figure, tables,
claims).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from experiments.runner import Run
from experiments.studies.plotting import (
    format_mean_std,
    markdown_table,
    plot_mean_std,
    save_figure,
    stack_curves,
    write_table,
    write_text,
)
from experiments.studies.sb3_variants import (
    ALGOS,
    VARIANT_NAMES,
    check_base_kwargs,
    final_value,
    history_lists,
    make_variant,
    ppo_proj_kl_bound,
    train_run,
    variant,
    variant_kwargs,
)

__all__ = ["ALGOS", "Config", "algo_kwargs", "make_env", "make_model", "report", "run", "runs"]

MUJOCO_TASKS: tuple[str, ...] = ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Ant-v5")

BOOTSTRAP_REPS = 2000
"""Resamples of the stratified bootstrap behind the report's intervals."""


def _zoo_trpo() -> dict[str, Any]:
    return {
        "n_envs": 2,
        "n_steps": 1024,
        "batch_size": 128,
        "gamma": 0.99,
        "gae_lambda": 0.95,
        "sub_sampling_factor": 1,
        "cg_max_steps": 25,
        "cg_damping": 0.1,
        "n_critic_updates": 20,
        "learning_rate": 1e-3,
    }


def _zoo_ppo() -> dict[str, Any]:
    return {
        "n_envs": 1,
        "n_steps": 2048,
        "batch_size": 64,
        "n_epochs": 10,
        "learning_rate": 3e-4,
        "gamma": 0.99,
        "gae_lambda": 0.95,
        "clip_range": 0.2,
        "ent_coef": 0.0,
    }


@dataclass
class Config:
    """Settings of the Appendix B experiment.

    Attributes:
        envs: gymnasium ids of the tasks (continuous actions; ``Discrete`` tasks work too).
        algos: variants to run, a subset of
            [`VARIANT_NAMES`][experiments.studies.sb3_variants.VARIANT_NAMES] (default: the
            paper's five, `ALGOS`).
        seeds: one run per (env, algo, seed).
        total_timesteps: environment steps per run (1M in the paper), ``>= 1``.
        trpo: keyword arguments of sb3-contrib's ``TRPO`` for ``TRPO`` and ``TRPO-Inq``, plus
            ``n_envs``; may hold ``policy_kwargs`` (``activation_fn`` as ``"tanh"``/``"relu"``).
        ppo: same for SB3's ``PPO`` (``PPO``, ``PPO-Inq``, ``PPO-BonusEnt``).
        trpo_env: per-task overrides of ``trpo``, e.g. ``{HalfCheetah-v5: {target_kl: 0.04}}``.
        ppo_env: per-task overrides of ``ppo``.
        normalize: wrap the environments in ``VecNormalize`` (observations and rewards).
        bonus_ent_coef: ``ent_coef`` of ``PPO-BonusEnt``, ``> 0``.
        entropy_end_std_ratio: the ``-Inq`` bound ends at the entropy of a Gaussian whose std is
            this times the initial one in every dimension, in ``(0, 1]``. Default 0.5 (-0.69
            nats per dimension at the end): the baselines lower their entropy by only about 0.2
            nats per dimension in their first 49k steps (measured on Hopper/Walker2d), so a bound
            that falls much faster (0.1, -2.3 nats/dim) lies below their own entropy and never
            binds; 0.5 is an estimate for 1M steps, check the "bound active" table.
        final_window: iterations averaged for the final return of a run, ``>= 1``.
        save_model: save each run's model (and ``VecNormalize`` statistics) beside its
            TensorBoard logs.
    """

    envs: list[str] = field(default_factory=lambda: list(MUJOCO_TASKS))
    algos: list[str] = field(default_factory=lambda: list(ALGOS))
    seeds: list[int] = field(default_factory=lambda: list(range(11)))
    total_timesteps: int = 1_000_000
    trpo: dict[str, Any] = field(default_factory=_zoo_trpo)
    ppo: dict[str, Any] = field(default_factory=_zoo_ppo)
    trpo_env: dict[str, dict[str, Any]] = field(
        default_factory=lambda: {"HalfCheetah-v5": {"target_kl": 0.04}}
    )
    ppo_env: dict[str, dict[str, Any]] = field(default_factory=dict)
    ppo_proj: dict[str, Any] = field(default_factory=dict)
    normalize: bool = True
    bonus_ent_coef: float = 0.01
    entropy_end_std_ratio: float = 0.5
    final_window: int = 10
    save_model: bool = True

    def __post_init__(self) -> None:
        if not self.envs:
            raise ValueError("envs must not be empty")
        unknown = [a for a in self.algos if a not in VARIANT_NAMES]
        if not self.algos or unknown:
            raise ValueError(
                f"algos must be a non-empty subset of {list(VARIANT_NAMES)}, got {self.algos}"
            )
        if not self.seeds:
            raise ValueError("seeds must not be empty")
        if self.total_timesteps < 1:
            raise ValueError(f"total_timesteps must be >= 1, got {self.total_timesteps}")
        if not self.bonus_ent_coef > 0.0:
            raise ValueError(f"bonus_ent_coef must be > 0, got {self.bonus_ent_coef}")
        if not 0.0 < self.entropy_end_std_ratio <= 1.0:
            raise ValueError(
                f"entropy_end_std_ratio must be in (0, 1], got {self.entropy_end_std_ratio}"
            )
        if self.final_window < 1:
            raise ValueError(f"final_window must be >= 1, got {self.final_window}")
        for name in ("trpo", "ppo"):
            check_base_kwargs(name, getattr(self, name), name)
            for env, overrides in getattr(self, f"{name}_env").items():
                check_base_kwargs(name, overrides, f"{name}_env.{env}")
            n_envs = getattr(self, name).get("n_envs", 1)
            if not isinstance(n_envs, int) or n_envs < 1:
                raise ValueError(f"{name}.n_envs must be an int >= 1, got {n_envs!r}")


def runs(cfg: Config) -> list[Run]:
    """One run per (env, algo, seed); ids like ``env=Hopper-v5,algo=PPO-Inq,seed=0``.

    Ordered seed first, so an interrupted experiment has the first seeds of every (task,
    variant) before the later ones.
    """
    return [
        Run.make(seed, env=env, algo=algo)
        for seed in cfg.seeds
        for env in cfg.envs
        for algo in cfg.algos
    ]


def algo_kwargs(cfg: Config, env_id: str, algo: str) -> dict[str, Any]:
    """The algorithm's keyword arguments for one (task, variant), ``n_envs`` included.

    Args:
        cfg: the config.
        env_id: the task.
        algo: one of `ALGOS`.

    Returns:
        ``cfg.trpo`` or ``cfg.ppo`` updated with the task's overrides (a copy); ``PPO-BonusEnt``
        gets ``ent_coef = cfg.bonus_ent_coef``.

    Raises:
        ValueError: for an unknown ``algo``.
    """
    name = variant(algo).base
    kwargs = copy.deepcopy(getattr(cfg, name))
    kwargs.update(copy.deepcopy(getattr(cfg, f"{name}_env").get(env_id, {})))
    return variant_kwargs(algo, kwargs, cfg.bonus_ent_coef)


def make_env(env_id: str, n_envs: int, seed: int, normalize: bool, gamma: float = 0.99) -> Any:
    """``n_envs`` copies of ``env_id`` in a ``DummyVecEnv`` (each under a ``Monitor``).

    Args:
        env_id: gymnasium id (``rl.envs`` is imported, so ``BitFlip-v0`` works).
        n_envs: number of copies, ``>= 1``.
        seed: seeds copy ``i`` with ``seed + i``.
        normalize: add ``VecNormalize`` (observations and rewards, discount ``gamma``).
        gamma: discount of the reward normalisation.

    Returns:
        The vectorised environment.
    """
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    import rl.envs  # noqa: F401 - registers BitFlip-v0

    venv = make_vec_env(env_id, n_envs=n_envs, seed=seed)
    if normalize:
        venv = VecNormalize(venv, gamma=gamma)
    return venv


def make_model(cfg: Config, env_id: str, algo: str, venv: Any, seed: int) -> Any:
    """Builds the (untrained) SB3 model of one variant.

    Args:
        cfg: the config.
        env_id: the task (for the per-task overrides).
        algo: one of `ALGOS`.
        venv: the environment from `make_env()`.
        seed: the model's seed.

    Returns:
        A ``PPO``, ``TRPO``, [`PPOInq`][rl.algos.PPOInq] or [`TRPOInq`][rl.algos.TRPOInq] on CPU.
        The ``-Inq`` variants start at the initial policy's entropy and end at that of a std
        ``cfg.entropy_end_std_ratio`` times the initial one.
    """
    from rl.policies import default_entropy_end

    kwargs = algo_kwargs(cfg, env_id, algo)
    log_std_init = float(kwargs.get("policy_kwargs", {}).get("log_std_init", 0.0))
    end = default_entropy_end(venv.action_space, log_std_init, cfg.entropy_end_std_ratio)
    return make_variant(
        algo,
        venv,
        seed=seed,
        kwargs=kwargs,
        bonus_ent_coef=cfg.bonus_ent_coef,
        inq_kwargs={"entropy_end": end},
        proj_kwargs=cfg.ppo_proj,
    )


RESULT_KEYS: tuple[str, ...] = (
    "env",
    "algo",
    "timesteps",
    "return",
    "entropy",
    "min_entropy",
    "final_return",
    "steps_per_s",
)
"""The keys of a result that the report reads (a record without one is rerun)."""


_HISTORY_KEYS = (
    "return_mean",
    "entropy",
    "entropy_unprojected",
    "min_entropy",
    "active_fraction",
    "kl_old_new",
    "kl_next_mean",
    "kl_next_p99",
    "kl_next_max",
)


_TRUST_REGION_KEYS = ("kl_max", "kl_next_mean", "kl_next_p99", "kl_next_max", "line_search_step")


def run(cfg: Config, run: Run, writer: Any, checkpoint_dir: str | None = None) -> dict[str, Any]:
    """Trains one variant on one task with one seed.

    Args:
        cfg: the config.
        run: carries ``seed`` and ``params`` ``env`` and ``algo``.
        writer: TensorBoard writer or ``None``; with ``cfg.save_model`` the model is saved into
            its directory as ``model.zip`` (and ``vecnormalize.pkl``).
        checkpoint_dir: the runner's folder for this run's progress: every
            [`CHECKPOINT_ITERATIONS`][experiments.studies.sb3_variants.CHECKPOINT_ITERATIONS]
            iterations the model is saved there, and an interrupted run continues from it (see
            [`train_run()`][experiments.studies.sb3_variants.train_run]); ``None``: one
            uninterrupted ``learn``.

    Returns:
        ``env``, ``algo``, per-iteration lists ``timesteps``, ``return`` (NaN where no episode
        ended), ``entropy``, ``min_entropy`` and ``active_fraction`` (share of the rollout's
        states where the projection was active; NaN for unconstrained variants), and
        ``final_return``, ``steps_per_s`` (of this attempt), ``resumed_at`` (timesteps at which
        the run continued from a checkpoint; empty if it was never interrupted).
    """
    env_id, algo = str(run.params["env"]), str(run.params["algo"])
    kwargs = algo_kwargs(cfg, env_id, algo)
    venv = make_env(
        env_id, int(kwargs.get("n_envs", 1)), run.seed, cfg.normalize, kwargs.get("gamma", 0.99)
    )
    model = make_model(cfg, env_id, algo, venv, run.seed)
    start = time.perf_counter()
    trained = train_run(model, cfg.total_timesteps, writer, checkpoint_dir)
    seconds = time.perf_counter() - start
    model = trained.model
    record = history_lists(trained.history, _HISTORY_KEYS)
    if writer is not None and cfg.save_model:
        model.save(Path(writer.log_dir) / "model.zip")
        if cfg.normalize:
            venv.save(str(Path(writer.log_dir) / "vecnormalize.pkl"))
    venv.close()
    if variant(algo).trust_region:  # per iteration: what the trust region held
        record["trust_region"] = {
            key: [math.nan if h.get(key) is None else float(h[key]) for h in hist]
            for hist in [model.trust_region_history]
            for key in _TRUST_REGION_KEYS
        }
    return {
        "env": env_id,
        "algo": algo,
        **record,
        "final_return": final_value(record["return"], cfg.final_window),
        "steps_per_s": trained.timesteps_trained / seconds,
        "resumed_at": trained.resumed_at,
    }


_ByKey = dict[tuple[str, str], list[tuple[int, dict]]]
"""(task, variant) -> ``(seed, result)`` of its runs, in the order of `runs()`."""


def _by_key(cfg: Config, results: dict[str, dict]) -> _ByKey:
    out: _ByKey = {}
    for run_ in runs(cfg):
        res = results.get(run_.id)
        if res is not None:
            key = (run_.params["env"], run_.params["algo"])
            out.setdefault(key, []).append((run_.seed, res))
    return out


def _figure(envs: list[str], algos: list[str], by_key: _ByKey, path: Path) -> None:
    """``appendix_b.png``: per task, the return per iteration (mean +/- std over seeds; top)
    and the entropy of each variant's first run (bottom; dashed: the bound)."""
    from matplotlib.figure import Figure

    colors = {a: f"C{i}" for i, a in enumerate(VARIANT_NAMES)}
    fig = Figure(figsize=(4.0 * max(len(envs), 1), 6.5), layout="constrained")
    axes = fig.subplots(2, max(len(envs), 1), squeeze=False)
    for j, env in enumerate(envs):
        top, bottom = axes[0, j], axes[1, j]
        for algo in algos:
            entries = by_key.get((env, algo))
            if not entries:
                continue
            returns = stack_curves([r["return"] for _, r in entries])
            x = np.asarray(max((r["timesteps"] for _, r in entries), key=len), dtype=float)
            plot_mean_std(top, x, returns, label=algo, color=colors[algo])
            first = min(entries, key=lambda e: e[0])[1]
            bottom.plot(first["timesteps"], first["entropy"], color=colors[algo], label=algo)
            if variant(algo).bounded:
                bottom.plot(
                    first["timesteps"], first["min_entropy"], color=colors[algo], ls="--", lw=0.8
                )
        seeds = {len(by_key.get((env, a), [])) for a in algos} - {0}
        n = "/".join(str(s) for s in sorted(seeds))
        top.set_title(f"{env} ({n} seeds)")
        top.set_ylabel("average return")
        bottom.set_ylabel("policy entropy, first run (nats)")
        bottom.set_xlabel("environment steps")
        for ax in (top, bottom):
            ax.grid(True, alpha=0.3)
    if envs:
        axes[0, 0].legend(fontsize="small")
        axes[1, 0].legend(fontsize="small", title="dashed: bound", title_fontsize="small")
    save_figure(fig, path)


def _returns_table(
    cfg: Config, envs: list[str], algos: list[str], by_key: _ByKey, path: Path
) -> str:
    """Writes the final-return table (mean +/- std over seeds per task and variant) to ``path``
    and returns its text."""
    rows = []
    for algo in algos:
        row: list[Any] = [algo]
        for env in envs:
            finals = [r["final_return"] for _, r in by_key.get((env, algo), [])]
            finals = [f for f in finals if not math.isnan(f)]
            row.append(f"{format_mean_std(finals, '.0f')} (n={len(finals)})" if finals else "n/a")
        rows.append(row)
    return write_table(
        path,
        ["variant", *envs],
        rows,
        title=(
            f"Appendix B: final return (mean of the last {cfg.final_window} iterations; "
            f"mean ± std over seeds), {cfg.total_timesteps} steps"
        ),
    )


def _bound_gap_text(envs: list[str], algos: list[str], by_key: _ByKey) -> str:
    """How close the ``-Inq`` policies stay to the bound in the second half of training (empty
    without a bounded variant)."""
    gap_rows = []
    for algo in [a for a in algos if variant(a).bounded]:
        row = [algo]
        for env in envs:
            gaps, steps = [], []
            for _, r in by_key.get((env, algo), []):
                entropy = np.asarray(r["entropy"], dtype=float)
                bound = np.asarray(r["min_entropy"], dtype=float)
                half = len(bound) // 2
                gaps.append(float(np.nanmean((entropy - bound)[half:])))
                steps.append(float(bound[0] - bound[-1]) / max(len(bound) - 1, 1))
            row.append(f"{np.mean(gaps):.3f} ({np.mean(steps):.3f})" if gaps else "n/a")
        gap_rows.append(row)
    if not gap_rows:
        return ""
    return (
        "\nPolicy entropy minus the bound in force, mean over the second half of the "
        "iterations and the seeds, in nats (in brackets: the step by which the bound falls "
        "per iteration). The bound of iteration k is set before its rollout; a gap of about "
        "one step means the update after the previous rollout ended on that rollout's "
        "bound, i.e. the constraint binds.\n\n"
    ) + markdown_table(["entropy - bound (step)", *envs], gap_rows)


def _trust_region_text(cfg: Config, envs: list[str], algos: list[str], by_key: _ByKey) -> str:
    """How far the acting policy of ``PPO-Proj`` moved, per iteration, on the states of the next
    rollout (which its update did not see): the worst iteration of each run, as multiples of
    the bound (empty without a trust-region variant)."""
    eps = ppo_proj_kl_bound(cfg.ppo_proj)
    rows = []
    for algo in [a for a in algos if variant(a).trust_region]:
        for key, label in [
            ("kl_next_mean", "mean"),
            ("kl_next_p99", "99th pct"),
            ("kl_next_max", "max"),
        ]:
            row = [f"{algo}: {label}"]
            for env in envs:
                worst = [
                    np.nanmax(r["trust_region"][key]) / eps for _, r in by_key.get((env, algo), [])
                ]
                row.append(" / ".join(f"{w:.2f}" for w in worst) if worst else "n/a")
            rows.append(row)
    if not rows:
        return ""
    return (
        f"\nPer-state KL between the acting policies of consecutive iterations, on the states of "
        f"the later rollout (not trained on), in its worst iteration, as multiples of the bound "
        f"eps = {eps:g}; one figure per seed:\n\n"
    ) + markdown_table(["KL(new || old) / eps", *envs], rows)


def report(cfg: Config, results: dict[str, dict], outdir: Path) -> None:
    """Writes ``appendix_b.png`` (return per iteration, entropy of the first run),
    ``appendix_b.md`` (final returns, mean +/- std over seeds; how close the -Inq policies stay to
    the bound; where every variant's entropy ends; how far PPO-Proj's acting policy moved per
    iteration; the claims with their intervals) and
    ``appendix_b_claims.png``, and prints the tables.

    Args:
        cfg: the config.
        results: run id -> result of `run()` (a partial set is fine: missing runs are left
            out, and the table says how many seeds each cell has).
        outdir: where to write.
    """
    by_key = _by_key(cfg, results)
    envs = [e for e in cfg.envs if any((e, a) in by_key for a in cfg.algos)]
    algos = [a for a in cfg.algos if any((e, a) in by_key for e in envs)]
    _figure(envs, algos, by_key, outdir / "appendix_b.png")
    text = _returns_table(cfg, envs, algos, by_key, outdir / "appendix_b.md")
    text += _bound_gap_text(envs, algos, by_key)
    text += _end_entropy_text(cfg, by_key, envs, algos)
    text += _trust_region_text(cfg, envs, algos, by_key)
    text += _claims_text(cfg, by_key, envs, outdir)
    write_text(outdir / "appendix_b.md", text)
    print(text)


def _end_entropy_text(
    cfg: Config,
    by_key: _ByKey,
    envs: list[str],
    algos: list[str],
) -> str:
    """Where each variant's entropy ends (mean of the last ``cfg.final_window`` iterations, mean
    over seeds) and where the ``-Inq`` bound ends, to tell whether the bound still holds the
    policies above where the unconstrained ones go."""
    rows = []
    for algo in algos:
        row: list[Any] = [algo]
        for env in envs:
            ends = [
                float(np.mean(np.asarray(r["entropy"], dtype=float)[-cfg.final_window :]))
                for _, r in by_key.get((env, algo), [])
            ]
            row.append(f"{np.mean(ends):.2f}" if ends else "n/a")
        rows.append(row)
    bound_row: list[Any] = ["bound at the end (-Inq)"]
    for env in envs:
        bounds = [
            float(r["min_entropy"][-1])
            for algo in algos
            if variant(algo).bounded
            for _, r in by_key.get((env, algo), [])
        ]
        bound_row.append(f"{bounds[0]:.2f}" if bounds else "n/a")
    if all(cell == "n/a" for cell in bound_row[1:]):
        return ""
    return (
        f"\nPolicy entropy at the end of training (mean of the last {cfg.final_window} "
        "iterations, mean over seeds), in nats, and the end of the -Inq bound:\n\n"
        + markdown_table(["entropy at the end", *envs], [*rows, bound_row])
    )


def _claims_text(cfg: Config, by_key: _ByKey, envs: list[str], outdir: Path) -> str:
    """Does the bound help? P(X-Inq > X) of the final return, per task and over all tasks (the
    mean of the per-task probabilities), with 95% stratified-bootstrap intervals; and the
    final return's IQM per task. Writes ``appendix_b_claims.png``."""
    from experiments.studies.statistics import (
        MIN_RUNS_FOR_VERDICT,
        compare,
        comparison_figure,
        comparison_table,
        interquartile_means,
    )

    def finals(algo: str, tasks: list[str]) -> list[list[float]]:
        return [[r["final_return"] for _, r in by_key.get((env, algo), [])] for env in tasks]

    pairs = [(a, b) for a in cfg.algos for b in variant(a).baselines]
    pairs = [(x, y) for x, y in pairs if y in cfg.algos]
    complete = [e for e in envs if all(by_key.get((e, a)) for pair in pairs for a in pair)]
    if not pairs or not complete:
        return ""
    comparisons = []
    for tasks, label in [([e], e) for e in complete] + [(complete, "all tasks")]:
        scores = {a: finals(a, tasks) for pair in pairs for a in pair}
        for c in compare(scores, pairs, reps=BOOTSTRAP_REPS):
            comparisons.append(dataclasses.replace(c, x=f"{c.x} [{label}]"))
    headers, rows = comparison_table(comparisons)
    comparison_figure(comparisons, outdir / "appendix_b_claims.png", "final return")
    iqm = interquartile_means(
        {a: finals(a, complete) for a in cfg.algos if all(by_key.get((e, a)) for e in complete)},
        reps=BOOTSTRAP_REPS,
    )
    iqm_rows = [
        [a, *(f"{p:.0f} [{lo:.0f}, {hi:.0f}]" for p, lo, hi in values)] for a, values in iqm.items()
    ]
    return (
        "\nFinal return, interquartile mean over seeds with its 95% bootstrap interval:\n\n"
        + markdown_table(["variant", *complete], iqm_rows)
        + "\nDoes the entropy bound help? Probability that a run of X ends above a run of Y "
        "(per task, and the mean over the tasks), with its 95% stratified-bootstrap interval "
        "(rliable); a claim holds when the interval lies above 0.5, and needs at least "
        f"{MIN_RUNS_FOR_VERDICT} runs of each variant per task.\n\n" + markdown_table(headers, rows)
    )
