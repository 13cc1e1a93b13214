r"""Fig. 2: constraining the entropy of TRPO and PPO on BitFlip (Sec. 7).

Five variants on ``BitFlip-v0`` ([`bitflip`][rl.envs.bitflip], ``n_bits`` bits, ``max_steps`` steps
per episode), 11 seeds in the paper:

* ``TRPO`` / ``PPO``: sb3-contrib's TRPO and SB3's PPO with the usual soft-max policy;
* ``TRPO-Inq`` / ``PPO-Inq``: [`TRPOInq`][rl.algos.TRPOInq] / [`PPOInq`][rl.algos.PPOInq], the hard
  constraint $\mathcal H(\pi(\cdot|s)) \ge \beta$ in every state (Eq. 7, the soft-max projection of
  Sec. 6), $\beta$ falling linearly once per iteration from ``entropy_start`` to ``entropy_end``
  (defaults: $0.99\log n$, just below the initial near-uniform policy's entropy, and 0, i.e. the
  constraint is released at the last iteration);
* ``PPO-BonusEnt``: PPO with an entropy bonus ``ent_coef = bonus_ent_coef`` (0.01).

Hyper-parameters: SB3's and sb3-contrib's defaults (PPO: ``lr 3e-4, batch 64, 10 epochs,
clip 0.2``; TRPO: ``lr 1e-3 (critic), batch 128, target_kl 0.01, 10 critic updates, 15 CG
steps``; both ``gamma 0.99, gae_lambda 0.95``, 64x64 tanh networks), except that the 2048 steps
of an iteration come from ``n_envs = 8`` environments x ``n_steps = 256`` instead of 1 x 2048:
the same data per update, with one policy forward pass per 8 environment steps in the rollouts.
No observation or reward normalisation.

One run per (variant, seed). The return of an iteration is the mean undiscounted return of the
episodes that ended during its rollout (the stochastic training policy, about 51 episodes), the
entropy the mean entropy of the policy on the rollout's states (see
[`EntropyMetricsCallback`][rl.callbacks.EntropyMetricsCallback]). The report draws ``fig2.png``:
left, the average return per iteration (mean +/- standard error over seeds) with the optimal return
([`optimal_return()`][rl.envs.bitflip.optimal_return]); right, the entropy of the first seed's run
per variant (dashed: the bound, dotted: the entropy before projection, for the ``-Inq`` variants);
and writes ``fig2.md``: the final return (mean of the last ``final_window`` iterations of a run,
then mean +/- standard error over seeds) beside the optimal return.

    python -m experiments configs/fig2.yaml --workers 2

The module reads top to bottom: config, runs, training, then the report (figure, tables,
claims).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from experiments.runner import Run
from experiments.studies.plotting import (
    markdown_table,
    save_figure,
    stack_curves,
    write_table,
    write_text,
)
from experiments.studies.sb3_variants import (
    ALGOS,
    VARIANT_NAMES,
    check_base_kwargs,
    drift_rows,
    final_value,
    history_lists,
    make_variant,
    ppo_proj_kl_bound,
    train_variant,
    variant,
    variant_kwargs,
)

__all__ = ["ALGOS", "Config", "make_model", "report", "run", "runs"]


PROJECTIONS: dict[str, dict[str, Any]] = {
    "mixture": {"softmax_method": "mixture"},
    "mixture_exact": {"softmax_method": "mixture", "exact": True},
    "tempered": {"softmax_method": "tempered"},
}
"""The soft-max projections the ``-Inq`` variants can use, as ``policy_kwargs``: the paper's
closed-form mixture (Sec. 6), the mixture on the boundary, and the tempered soft-max (the KL
projection onto the bound)."""


@dataclass
class Config:
    """Settings of the Fig. 2 experiment.

    Attributes:
        algos: variants to run, a subset of
            [`VARIANT_NAMES`][experiments.studies.sb3_variants.VARIANT_NAMES] (default: the
            paper's five, `ALGOS`); ``PPO-Proj`` runs once per projection, as the ``-Inq``
            variants.
        seeds: one run per (algo, projection, seed).
        n_bits: BitFlip's number of bits (and actions), in [1, 20].
        max_steps: BitFlip's episode length, >= 1.
        total_timesteps: environment steps per run, >= 1.
        n_envs: environments per run (``DummyVecEnv``), >= 1.
        trpo: keyword arguments of sb3-contrib's ``TRPO`` (``TRPO``, ``TRPO-Inq``).
        ppo: keyword arguments of SB3's ``PPO`` (``PPO``, ``PPO-Inq``, ``PPO-BonusEnt``).
        bonus_ent_coef: ``ent_coef`` of ``PPO-BonusEnt``, > 0.
        entropy_start: first bound of the ``-Inq`` variants (nats); ``None``: ``0.99 log n``.
        entropy_end: last bound of the ``-Inq`` variants (nats); ``None``: 0.
        entropy_end_iteration: the iteration count at which the bound reaches ``entropy_end``
            (and stays); ``None``: the last iteration (the bound falls over the whole run).
        projections: the soft-max projections of the ``-Inq`` variants, keys of
            `PROJECTIONS`; each ``-Inq`` variant runs once per projection.
        final_window: iterations averaged for the final return of a run, >= 1.
        bootstrap_reps: resamples of the stratified bootstrap in the report.
    """

    algos: list[str] = field(default_factory=lambda: list(ALGOS))
    seeds: list[int] = field(default_factory=lambda: list(range(11)))
    n_bits: int = 4
    max_steps: int = 40
    total_timesteps: int = 204_800
    n_envs: int = 8
    trpo: dict[str, Any] = field(default_factory=lambda: {"n_steps": 256})
    ppo: dict[str, Any] = field(default_factory=lambda: {"n_steps": 256})
    bonus_ent_coef: float = 0.01
    entropy_start: float | None = None
    entropy_end: float | None = None
    entropy_end_iteration: int | None = None
    projections: list[str] = field(default_factory=lambda: ["mixture"])
    final_window: int = 5
    bootstrap_reps: int = 2000

    def __post_init__(self) -> None:
        unknown = [a for a in self.algos if a not in VARIANT_NAMES]
        if not self.algos or unknown:
            raise ValueError(
                f"algos must be a non-empty subset of {list(VARIANT_NAMES)}, got {self.algos}"
            )
        if not self.seeds:
            raise ValueError("seeds must not be empty")
        if not 1 <= self.n_bits <= 20:
            raise ValueError(f"n_bits must be in [1, 20], got {self.n_bits}")
        for name in ("max_steps", "total_timesteps", "n_envs", "final_window", "bootstrap_reps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.bonus_ent_coef > 0.0:
            raise ValueError(f"bonus_ent_coef must be > 0, got {self.bonus_ent_coef}")
        log_n = math.log(self.n_bits)
        for name in ("entropy_start", "entropy_end"):
            value = getattr(self, name)
            if value is not None and not value < log_n:
                raise ValueError(f"{name} must be < log(n_bits) = {log_n:.4g}, got {value}")
        if self.entropy_end_iteration is not None and self.entropy_end_iteration < 1:
            raise ValueError(
                f"entropy_end_iteration must be >= 1, got {self.entropy_end_iteration}"
            )
        check_base_kwargs("trpo", self.trpo, "trpo")
        check_base_kwargs("ppo", self.ppo, "ppo")
        bad = [p for p in self.projections if p not in PROJECTIONS]
        if not self.projections or bad:
            raise ValueError(
                f"projections must be a non-empty subset of {list(PROJECTIONS)}, got "
                f"{self.projections}"
            )


def variant_name(algo: str, projection: str | None) -> str:
    """The label of a run's variant: ``PPO-Inq (tempered)``, or ``PPO`` for the baselines."""
    return f"{algo} ({projection})" if projection is not None else algo


def runs(cfg: Config) -> list[Run]:
    """One run per (algo, seed) and, for the ``-Inq`` variants, per projection; ids like
    ``algo=PPO-Inq,projection=tempered,seed=0``, seeds outermost.

    Everything that changes a run's result is in its params (the variant's hyper-parameters
    included), so a changed config never reuses stale results.
    """
    out = []
    for seed in cfg.seeds:
        for algo in cfg.algos:
            projections = cfg.projections if variant(algo).bounded else [None]
            for projection in projections:
                params = {"algo": algo, **_run_settings(cfg, algo, projection)}
                head = f"algo={algo}" + (f",projection={projection}" if projection else "")
                out.append(Run(f"{head},seed={seed}", seed, params))
    return out


def _run_settings(cfg: Config, algo: str, projection: str | None) -> dict[str, Any]:
    settings: dict[str, Any] = {
        "n_bits": cfg.n_bits,
        "max_steps": cfg.max_steps,
        "steps": cfg.total_timesteps,
        "n_envs": cfg.n_envs,
        "kwargs": algo_kwargs(cfg, algo),
    }
    if projection is not None:
        settings["projection"] = projection
        settings["entropy"] = [cfg.entropy_start, cfg.entropy_end, cfg.entropy_end_iteration]
    return settings


def algo_kwargs(cfg: Config, algo: str) -> dict[str, Any]:
    """Keyword arguments of the variant's SB3 class: ``cfg.trpo`` or ``cfg.ppo``, and
    ``ent_coef = cfg.bonus_ent_coef`` for ``PPO-BonusEnt``."""
    base = cfg.trpo if variant(algo).base == "trpo" else cfg.ppo
    return variant_kwargs(algo, base, cfg.bonus_ent_coef)


def inq_kwargs(cfg: Config, projection: str) -> dict[str, Any]:
    """What the ``-Inq`` variants get on top: the schedule (None: the defaults of
    PPOInq/TRPOInq) and the soft-max projection's ``policy_kwargs``."""
    return {
        "entropy_start": cfg.entropy_start,
        "entropy_end": cfg.entropy_end,
        "entropy_end_iteration": cfg.entropy_end_iteration,
        "policy_kwargs": dict(PROJECTIONS[projection]),
    }


def make_model(cfg: Config, algo: str, seed: int, projection: str | None = None) -> Any:
    """The untrained model of one variant on ``cfg.n_envs`` BitFlip environments.

    Args:
        cfg: the config.
        algo: one of `ALGOS`.
        seed: seeds the model and the environments (copy i gets ``seed + i``).
        projection: the ``-Inq`` variants' soft-max projection (default: the first of
            ``cfg.projections``).

    Returns:
        A ``TRPO``, ``PPO``, [`TRPOInq`][rl.algos.TRPOInq] or [`PPOInq`][rl.algos.PPOInq] on CPU.
    """
    from stable_baselines3.common.env_util import make_vec_env

    import rl.envs  # noqa: F401 - registers BitFlip-v0

    venv = make_vec_env(
        "BitFlip-v0",
        n_envs=cfg.n_envs,
        seed=seed,
        env_kwargs={"n_bits": cfg.n_bits, "max_steps": cfg.max_steps},
    )
    return make_variant(
        algo,
        venv,
        seed=seed,
        kwargs=algo_kwargs(cfg, algo),
        bonus_ent_coef=cfg.bonus_ent_coef,
        inq_kwargs=inq_kwargs(cfg, projection or cfg.projections[0]),
    )


RESULT_KEYS: tuple[str, ...] = (
    "algo",
    "projection",
    "seed",
    "timesteps",
    "return",
    "entropy",
    "entropy_unprojected",
    "min_entropy",
    "final_return",
    "steps_per_s",
)
"""The keys of a result that the report reads (a record without one is rerun)."""


_HISTORY_KEYS = (
    "return_mean",
    "entropy",
    "entropy_unprojected",
    "entropy_unprojected_min",
    "min_entropy",
    "active_fraction",
    "logit_spread",
    "mixture_weight",
    "inverse_temperature",
    "kl_old_new",
    "kl_next_mean",
    "kl_next_p99",
    "kl_next_max",
)


def run(cfg: Config, run: Run, writer: Any) -> dict[str, Any]:
    """Trains one variant with one seed.

    Args:
        cfg: the config.
        run: carries ``seed`` and ``params["algo"]``.
        writer: TensorBoard writer or ``None``; SB3's logger (``rollout/*``, ``train/*``,
            ``policy/*``) then writes into its directory.

    Returns:
        ``algo``, ``projection`` (None for the baselines), ``seed``, per-iteration lists
        ``timesteps``, ``return`` (NaN where no episode ended), ``entropy``,
        ``entropy_unprojected`` (mean and ``_min`` over the rollout's states), ``min_entropy``
        (NaN for unconstrained variants), ``active_fraction``, ``logit_spread``,
        ``mixture_weight`` / ``inverse_temperature`` (where the projection acts), ``kl_old_new``,
        ``kl_next_mean`` / ``_p99`` / ``_max`` (how far the acting policy moved per state, see
        [`EntropyMetricsCallback`][rl.callbacks.EntropyMetricsCallback]), plus ``final_return``,
        ``optimal_return`` and ``steps_per_s``.
    """
    from rl.envs.bitflip import optimal_return

    algo = str(run.params["algo"])
    projection = run.params.get("projection")
    model = make_model(cfg, algo, run.seed, projection)
    start = time.perf_counter()
    history = train_variant(model, cfg.total_timesteps, writer)
    seconds = time.perf_counter() - start
    model.get_env().close()
    record = history_lists(history, _HISTORY_KEYS)
    return {
        "algo": algo,
        "projection": projection,
        "seed": run.seed,
        **record,
        "final_return": final_value(record["return"], cfg.final_window),
        "optimal_return": optimal_return(cfg.n_bits, cfg.max_steps),
        "steps_per_s": model.num_timesteps / seconds,
    }


def _mean_stderr(values: Any) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard error (ddof=1; 0 for one run) over axis 0, ignoring NaNs."""
    arr = np.asarray(values, dtype=float)
    count = np.sum(~np.isnan(arr), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.nanmean(arr, axis=0)
        std = np.nanstd(arr, axis=0, ddof=1) if arr.shape[0] > 1 else np.zeros_like(mean)
        stderr = np.where(count > 1, std / np.sqrt(np.maximum(count, 1)), 0.0)
    return mean, stderr


def _by_variant(cfg: Config, results: dict[str, dict]) -> dict[str, list[dict]]:
    """Variant label -> the results of its runs, in the order of `runs()`."""
    out: dict[str, list[dict]] = {}
    for run_ in runs(cfg):
        res = results.get(run_.id)
        if res is not None:
            label = variant_name(str(run_.params["algo"]), run_.params.get("projection"))
            out.setdefault(label, []).append(res)
    return out


def claims(cfg: Config, by_variant: dict[str, list[dict]]) -> list:
    """For every ``-Inq`` variant and projection: does it improve on its base algorithm
    (``TRPO-Inq (p)`` vs ``TRPO``, ``PPO-Inq (p)`` vs ``PPO``; ``PPO-Proj (p)`` also vs
    ``PPO-Inq (p)``)? Probability of improvement of the final return over seeds, with its
    stratified-bootstrap interval."""
    from experiments.studies.statistics import compare

    def label(algo: str, p: str) -> str:
        return variant_name(algo, p if variant(algo).bounded else None)

    pairs = [
        (variant_name(algo, p), label(base, p))
        for algo in cfg.algos
        if variant(algo).bounded
        for p in cfg.projections
        for base in variant(algo).baselines
        if base in cfg.algos
    ]
    scores = {k: [[r["final_return"] for r in v]] for k, v in by_variant.items()}
    return compare(scores, pairs, reps=cfg.bootstrap_reps)


def _median_at(entries: list[dict], iteration: int, key: str) -> float:
    """The median over runs of ``entry[key][iteration]`` (NaN where no run has it)."""
    values = [float(r[key][iteration]) for r in entries if len(r.get(key, [])) > iteration]
    finite = [v for v in values if not math.isnan(v)]
    return float(np.median(finite)) if finite else math.nan


def _diagnostics_text(by_variant: dict[str, list[dict]]) -> str:
    """What the projections did, as the runs logged it: at the middle and the last iteration,
    the policy's entropy, the entropy of the unprojected soft-max r (mean and minimum over the
    rollout's states), the logits' spread and the share of states where the projection acts,
    each the median over seeds."""
    rows = []
    for label, entries in by_variant.items():
        if entries[0].get("projection") is None or "entropy_unprojected_min" not in entries[0]:
            continue
        last = min(len(r["entropy"]) for r in entries) - 1
        for name, it in (("middle", last // 2), ("last", last)):
            med = functools.partial(_median_at, entries, it)
            rows.append(
                [
                    label,
                    f"{name} ({it + 1})",
                    f"{med('min_entropy'):.2f}",
                    f"{med('entropy'):.2f}",
                    f"{med('entropy_unprojected'):.3f}",
                    f"{med('entropy_unprojected_min'):.3f}",
                    f"{med('logit_spread'):.1f}",
                    f"{med('active_fraction'):.2f}",
                ]
            )
    if not rows:
        return ""
    headers = [
        "variant",
        "iteration",
        "bound",
        "H(pi)",
        "H(r)",
        "min H(r)",
        "logit spread",
        "active",
    ]
    return (
        "\nWhat the projection did (medians over seeds of the rollout's means; r is the "
        "soft-max before the projection):\n\n" + markdown_table(headers, rows)
    )


def _drift_text(cfg: Config, by_variant: dict[str, list[dict]]) -> str:
    """How far the acting policy moved per iteration on the next rollout's states, as
    multiples of ``PPO-Proj``'s ``kl_bound`` (empty without a ``PPO-Proj`` run, or for records
    without the measure)."""
    if not any(variant(a).trust_region for a in cfg.algos):
        return ""
    eps = ppo_proj_kl_bound({})
    rows = drift_rows(by_variant, eps)
    if not rows:
        return ""
    return (
        "\nPer-state KL(pi_k || pi_k-1) between the policies that collected two consecutive "
        "rollouts, on the later rollout's states (not trained on), in each run's worst "
        f"iteration, as multiples of PPO-Proj's eps = {eps:g}; one figure per seed:\n\n"
        + markdown_table(["variant", "mean", "99th percentile", "max"], rows)
    )


def _figure(cfg: Config, by_variant: dict[str, list[dict]], path: Path) -> None:
    """``fig2.png``: left the return per iteration (mean +/- s.e. over seeds) with the optimum,
    right the entropy of each variant's first run (dashed: the bound, dotted: before the
    projection)."""
    from matplotlib.figure import Figure

    from rl.envs.bitflip import optimal_return

    optimum = optimal_return(cfg.n_bits, cfg.max_steps)
    colors = {label: f"C{i}" for i, label in enumerate(by_variant)}
    fig = Figure(figsize=(12.0, 4.4), layout="constrained")
    left, right = fig.subplots(1, 2)
    for label, entries in by_variant.items():
        mean, err = _mean_stderr(stack_curves([r["return"] for r in entries]))
        x = np.arange(1, mean.shape[0] + 1)
        left.plot(x, mean, color=colors[label], label=f"{label} (n={len(entries)})")
        left.fill_between(x, mean - err, mean + err, color=colors[label], alpha=0.2, lw=0)
        first = min(entries, key=lambda r: r["seed"])
        xi = np.arange(1, len(first["entropy"]) + 1)
        right.plot(xi, first["entropy"], color=colors[label], label=label)
        if first.get("projection") is not None:
            right.plot(xi, first["min_entropy"], color=colors[label], ls="--", lw=0.8)
            right.plot(xi, first["entropy_unprojected"], color=colors[label], ls=":", lw=0.8)
    left.axhline(optimum, color="k", ls="--", lw=0.8, label=f"optimal ({optimum:g})")
    left.set_xlabel("policy iteration")
    left.set_ylabel("average return (mean ± s.e. over seeds)")
    left.set_title(f"BitFlip, {cfg.n_bits} bits, {cfg.max_steps} steps")
    right.set_xlabel("policy iteration")
    right.set_ylabel("policy entropy, first run (nats)")
    right.set_title("dashed: bound, dotted: before projection")
    for ax in (left, right):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize="x-small")
    save_figure(fig, path)


def _returns_table(cfg: Config, by_variant: dict[str, list[dict]], path: Path) -> str:
    """Writes ``fig2.md``'s first table (final return IQM with its interval, mean, extremes,
    speed per variant) and returns its text."""
    from experiments.studies.statistics import interquartile_means
    from rl.envs.bitflip import optimal_return

    optimum = optimal_return(cfg.n_bits, cfg.max_steps)
    finals = {k: [[r["final_return"] for r in v]] for k, v in by_variant.items()}
    iqm = interquartile_means(finals, reps=cfg.bootstrap_reps)
    rows = []
    for label, entries in by_variant.items():
        values = [r["final_return"] for r in entries if not math.isnan(r["final_return"])]
        point, low, high = iqm[label][0]
        speed = float(np.mean([r["steps_per_s"] for r in entries]))
        rows.append(
            [
                label,
                len(values),
                f"{point:.1f} [{low:.1f}, {high:.1f}]",
                f"{np.mean(values):.1f}" if values else "n/a",
                f"{min(values):.1f} / {max(values):.1f}" if values else "n/a",
                f"{speed:.0f}",
            ]
        )
    headers = ["variant", "seeds", "final return IQM [95% CI]", "mean", "worst / best seed"]
    return write_table(
        path,
        [*headers, "steps/s"],
        rows,
        title=(
            f"Fig. 2: BitFlip ({cfg.n_bits} bits, {cfg.max_steps} steps, optimum {optimum:g}); "
            f"final return = mean of the last {cfg.final_window} iterations of a run, "
            f"{cfg.total_timesteps} steps per run"
        ),
    )


def _claims_text(cfg: Config, by_variant: dict[str, list[dict]], figure: Path) -> str:
    """The claims table (each ``-Inq`` variant against its base), drawn into ``figure``; empty
    when no pair has runs."""
    from experiments.studies.statistics import comparison_figure, comparison_table

    comparisons = claims(cfg, by_variant)
    if not comparisons:
        return ""
    headers, rows = comparison_table(comparisons)
    comparison_figure(comparisons, figure, f"BitFlip, {cfg.n_bits} bits: final return")
    return (
        "\nDoes the entropy bound help? Probability that a run of X ends above a run of Y, "
        "with its 95% stratified-bootstrap interval over seeds (rliable); a claim holds when "
        "the interval lies above 0.5.\n\n" + markdown_table(headers, rows)
    )


def report(cfg: Config, results: dict[str, dict], outdir: Path) -> None:
    """Writes ``fig2.png`` (returns and entropies), ``fig2_claims.png`` (probabilities of
    improvement) and ``fig2.md``, and prints the tables.

    Args:
        cfg: the config.
        results: run id -> result of `run()` (missing runs are left out; the tables give the
            number of seeds of each row).
        outdir: where to write.
    """
    by_variant = _by_variant(cfg, results)
    _figure(cfg, by_variant, outdir / "fig2.png")
    text = _returns_table(cfg, by_variant, outdir / "fig2.md")
    text += _diagnostics_text(by_variant)
    text += _drift_text(cfg, by_variant)
    text += _claims_text(cfg, by_variant, outdir / "fig2_claims.png")
    write_text(outdir / "fig2.md", text)
    print(text)
