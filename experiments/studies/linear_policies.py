r"""Linear policies on MuJoCo (the setting of Mania et al., 2018): ProjectionPS, MORE, CMA-ES.

``algos`` may also name ``ProjectionPS-CSA`` and ``CAS-MORE``, the two with the entropy set by
cumulative step-size adaptation (see [`searchers`][experiments.studies.searchers]).

The policy is $a = M\,\mathrm{diag}(\sigma_s)^{-1}(s - \mu_s)$ with $\theta = \mathrm{vec}(M)$
(no bias, as in Mania et al.'s ARS), $\mu_s, \sigma_s$ the running mean and standard deviation of
every state visited so far (their observation normalization, "V2"; frozen during an iteration,
updated after it), and $f(\theta)$ the undiscounted return of one episode (at most
``horizon`` steps, the environments' own rewards). Each iteration samples
$K = \lfloor 4 + 3\ln d\rfloor$ parameter vectors from the search distribution
$\mathcal N(0, \sigma_0^2I)$ at the start, runs one episode of each, the K episodes batched
over a gymnasium ``SyncVectorEnv`` (one policy per sub-environment, actions from one batched
matrix product; a sub-environment's return stops counting at its first termination or
truncation) and updates the distribution. Every ``eval_every`` iterations the mean policy is
evaluated on ``eval_episodes`` further episodes (not counted as training episodes).

One run is one (environment, algorithm, seed). The report draws ``linear_policies.png`` (the
evaluation return against training episodes, mean and one standard deviation over seeds, one
panel per environment) and writes ``linear_policies.md`` (final return, mean over seeds with its
95% bootstrap interval, per environment and algorithm, the training episodes each seed took to
reach `THRESHOLDS`, beside Mania et al.'s figures) and
``linear_policies_summary.json``. The mean, not the IQM of the SB3 studies, is what Mania et al.
report, so the two stay comparable.

    python -m experiments configs/linear_policies.yaml
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from experiments.runner import Run
from experiments.studies.plotting import plot_mean_std, save_figure, write_table, write_text
from experiments.studies.searchers import CAS_MORE_EPS, SEARCHERS, make_searcher
from experiments.tools.cma_es import CMAES

__all__ = ["ALGOS", "MANIA", "THRESHOLDS", "Config", "episodes_to_reach", "report", "run", "runs"]

ALGOS: tuple[str, ...] = tuple(a for a in SEARCHERS if a != "REPS")
"""Every searcher of the study (see [`searchers`][experiments.studies.searchers])."""
DEFAULT_ALGOS: tuple[str, ...] = ("ProjectionPS", "MORE", "CMA-ES")
MANIA: dict[str, str] = {
    "Swimmer-v5": "ARS: average return > 325 (their Table 1 threshold, reached by V1/V2)",
    "Hopper-v5": "ARS V2-t: 3120 threshold (Table 1), up to ~3900 (Table 3)",
    "HalfCheetah-v5": "ARS V2-t: 3430 threshold (Table 1), up to ~6700 (Table 3)",
}
"""Mania et al. (2018)'s figures for the MuJoCo v1 tasks (they used gym's -v1 versions)."""
THRESHOLDS: dict[str, float] = {"Swimmer-v5": 325.0, "Hopper-v5": 3000.0, "HalfCheetah-v5": 3430.0}
"""The return whose first crossing by the mean policy the report counts episodes to."""


@dataclass
class Config:
    """Settings of the linear-policy study.

    Attributes:
        envs: gymnasium MuJoCo environment ids.
        algos: a subset of ``ALGOS``.
        seeds: one run per seed, environment and algorithm.
        env_seeds: seeds of single environments, in place of ``seeds`` (e.g. fewer for the
            slower Hopper).
        iterations: search updates per run (K training episodes each).
        horizon: most steps per episode.
        eps: the KL bound of ProjectionPS, ProjectionPS-CSA and MORE.
        cas_more_eps: the KL bound of CAS-MORE (see
            [`CAS_MORE_EPS`][experiments.studies.searchers.CAS_MORE_EPS]).
        beta: their entropy bound, in [0, eps).
        more_ridge: MORE's ridge penalty.
        sigma0: initial standard deviation of every policy parameter, > 0.
        eval_every: iterations between evaluations of the mean policy, >= 1.
        eval_episodes: episodes per evaluation, >= 1.
    """

    envs: list[str] = field(default_factory=lambda: ["Swimmer-v5", "Hopper-v5"])
    algos: list[str] = field(default_factory=lambda: list(DEFAULT_ALGOS))
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    env_seeds: dict[str, list[int]] = field(default_factory=dict)
    iterations: int = 100
    horizon: int = 1000
    eps: float = 0.1
    cas_more_eps: float = CAS_MORE_EPS
    beta: float = 0.05
    more_ridge: float = 0.1
    sigma0: float = 0.2
    eval_every: int = 10
    eval_episodes: int = 2

    def __post_init__(self) -> None:
        bad = [a for a in self.algos if a not in ALGOS]
        if not self.algos or bad:
            raise ValueError(f"algos must be a non-empty subset of {list(ALGOS)}, got {self.algos}")
        if not self.envs:
            raise ValueError("envs must not be empty")
        if not self.seeds:
            raise ValueError("seeds must not be empty")
        for env, seeds in self.env_seeds.items():
            if env not in self.envs or not seeds:
                raise ValueError(
                    f"env_seeds must map envs {self.envs} to non-empty seed lists, got {env!r}: "
                    f"{seeds!r}"
                )
        for name in ("iterations", "horizon", "eval_every", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.beta < self.eps:
            raise ValueError(f"beta must be in [0, eps) with eps > 0, got {self.beta}, {self.eps}")
        if not self.sigma0 > 0:
            raise ValueError(f"sigma0 must be > 0, got {self.sigma0}")
        if not self.cas_more_eps > 0:
            raise ValueError(f"cas_more_eps must be > 0, got {self.cas_more_eps}")

    def seeds_of(self, env: str) -> list[int]:
        """The seeds ``env`` runs with."""
        return list(self.env_seeds.get(env, self.seeds))


def runs(cfg: Config) -> list[Run]:
    """One run per (environment, algorithm, seed)."""
    return [
        Run.make(s, env=e, algo=a) for e in cfg.envs for a in cfg.algos for s in cfg.seeds_of(e)
    ]


class RunningStats:
    """Running mean and variance of states (Welford, batched), as ARS's state filter."""

    def __init__(self, n: int) -> None:
        self.count = 0
        self.mean = np.zeros(n)
        self.m2 = np.zeros(n)

    def update(self, states: np.ndarray) -> None:
        """Adds ``states [m, n]``."""
        if len(states) == 0:
            return
        m = len(states)
        mean = states.mean(0)
        m2 = ((states - mean) ** 2).sum(0)
        delta = mean - self.mean
        total = self.count + m
        self.mean = self.mean + delta * m / total
        self.m2 = self.m2 + m2 + delta**2 * self.count * m / total
        self.count = total

    @property
    def std(self) -> np.ndarray:
        """The standard deviation, 1 where it is (nearly) zero or before two states."""
        if self.count < 2:
            return np.ones_like(self.mean)
        std = np.sqrt(self.m2 / self.count)
        return np.where(std > 1e-8, std, 1.0)


def rollouts(
    venv: Any, thetas: np.ndarray, stats: RunningStats, horizon: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """One episode per policy ``thetas [k, act * obs]``, batched over ``venv`` (k envs).

    Returns:
        ``(returns [k], visited states [m, obs])``.
    """
    k = thetas.shape[0]
    obs_dim = venv.single_observation_space.shape[0]
    act_dim = venv.single_action_space.shape[0]
    mats = thetas.reshape(k, act_dim, obs_dim)
    obs, _ = venv.reset(seed=seed)
    alive = np.ones(k, dtype=bool)
    total = np.zeros(k)
    visited = []
    mean, std = stats.mean.copy(), stats.std.copy()
    low, high = venv.single_action_space.low, venv.single_action_space.high
    for _ in range(horizon):
        visited.append(obs[alive])
        act = np.einsum("kao,ko->ka", mats, (obs - mean) / std)
        obs, rew, term, trunc, _ = venv.step(np.clip(act, low, high))
        total += np.where(alive, rew, 0.0)
        alive &= ~(term | trunc)
        if not alive.any():
            break
    return total, np.concatenate(visited)


def _make_venv(env_id: str, k: int) -> Any:
    import gymnasium as gym

    return gym.vector.SyncVectorEnv(
        [lambda: gym.make(env_id) for _ in range(k)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )


def run(cfg: Config, run: Run, writer: Any) -> dict[str, Any]:
    """One algorithm on one environment with one seed.

    Returns:
        ``env``, ``algo``, ``d``, ``K``, ``episodes`` (training episodes at each evaluation),
        ``eval_return`` (mean return of the mean policy there), ``train_return`` (mean return
        of each iteration's K episodes), ``final_return`` (the last evaluation),
        ``seconds``.
    """
    env_id, algo = str(run.params["env"]), str(run.params["algo"])
    probe = _make_venv(env_id, 1)
    obs_dim = probe.single_observation_space.shape[0]
    act_dim = probe.single_action_space.shape[0]
    probe.close()
    d = obs_dim * act_dim
    k = int(4 + 3 * math.log(d))
    venv = _make_venv(env_id, k)
    eval_venv = _make_venv(env_id, cfg.eval_episodes)
    stats = RunningStats(obs_dim)
    mean0 = torch.zeros(d, dtype=torch.float64)
    cov0 = cfg.sigma0**2 * torch.eye(d, dtype=torch.float64)
    searcher: Any = make_searcher(
        algo,
        mean0,
        cov0,
        eps=cfg.eps,
        cas_more_eps=cfg.cas_more_eps,
        beta=cfg.beta,
        more_ridge=cfg.more_ridge,
        sigma0=cfg.sigma0,
        population=k,
        seed=run.seed,
    )
    episodes, evals, train = [], [], []
    start = time.perf_counter()

    def evaluate(it: int) -> None:
        theta = np.repeat(searcher.mean.numpy()[None], cfg.eval_episodes, 0)
        ret, _ = rollouts(eval_venv, theta, stats, cfg.horizon, 10_000 + run.seed * 1000 + it)
        episodes.append(it * k)
        evals.append(float(ret.mean()))
        if writer is not None:
            writer.add_scalar("eval/return", evals[-1], it * k)

    evaluate(0)
    for it in range(1, cfg.iterations + 1):
        if isinstance(searcher, CMAES):
            thetas = searcher.ask()
        else:
            thetas = searcher.ask(k).numpy()
        ret, visited = rollouts(venv, thetas, stats, cfg.horizon, run.seed * 100_000 + it)
        if isinstance(searcher, CMAES):
            searcher.tell(thetas, ret)
        else:
            searcher.tell(torch.as_tensor(thetas), torch.as_tensor(ret))
        stats.update(visited)
        train.append(float(ret.mean()))
        if writer is not None:
            writer.add_scalar("train/return", train[-1], it * k)
        if it % cfg.eval_every == 0 or it == cfg.iterations:
            evaluate(it)
    venv.close()
    eval_venv.close()
    return {
        "env": env_id,
        "algo": algo,
        "d": d,
        "K": k,
        "episodes": episodes,
        "eval_return": evals,
        "train_return": train,
        "final_return": evals[-1],
        "seconds": time.perf_counter() - start,
    }


RESULT_KEYS: tuple[str, ...] = ("env", "algo", "d", "K", "episodes", "eval_return", "final_return")
"""The keys of a result that the report reads (a record without one is rerun)."""


def _by_env_algo(cfg: Config, results: dict[str, dict]) -> dict[tuple[str, str], list[dict]]:
    """(env, algo) -> the results of its runs, for the pairs that have any."""
    out: dict[tuple[str, str], list[dict]] = {}
    for env in cfg.envs:
        for algo in cfg.algos:
            rs = [r for r in results.values() if r["env"] == env and r["algo"] == algo]
            if rs:
                out[(env, algo)] = rs
    return out


def _figure(cfg: Config, groups: dict[tuple[str, str], list[dict]], path: Path) -> None:
    """``linear_policies.png``: the mean policy's return against training episodes (mean +/-
    std over seeds), one panel per environment."""
    from matplotlib.figure import Figure

    envs = list(dict.fromkeys(env for env, _ in groups))
    fig = Figure(figsize=(4.2 * len(envs), 3.4), layout="constrained")
    axes = fig.subplots(1, len(envs), squeeze=False)[0]
    for ax, env in zip(axes, envs, strict=True):
        for i, algo in enumerate(cfg.algos):
            rs = groups.get((env, algo))
            if rs is None:
                continue
            n = min(len(r["eval_return"]) for r in rs)
            curves = np.array([r["eval_return"][:n] for r in rs])
            x = np.asarray(rs[0]["episodes"][:n])
            plot_mean_std(ax, x, curves, label=f"{algo} ({len(rs)} seeds)", color=f"C{i}")
        ax.set_title(env)
        ax.set_xlabel("training episodes")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize="small")
    axes[0].set_ylabel("return of the mean policy")
    save_figure(fig, path)


def episodes_to_reach(result: dict[str, Any], threshold: float) -> int | None:
    """Training episodes before the first evaluation of the mean policy at or above
    ``threshold`` (``None`` when none is)."""
    for episodes, ret in zip(result["episodes"], result["eval_return"], strict=True):
        if ret >= threshold:
            return int(episodes)
    return None


def _reached_cell(threshold: float | None, reached: list[int | None]) -> str:
    """``"n/N seeds; episodes e1, e2, -"`` for the table (``-``: not reached)."""
    if threshold is None:
        return "-"
    hits = sum(e is not None for e in reached)
    each = ", ".join("-" if e is None else str(e) for e in reached)
    return f"{hits}/{len(reached)} seeds; {each}"


def _finals(
    groups: dict[tuple[str, str], list[dict]],
) -> tuple[list[list[Any]], dict[str, Any]]:
    """The table rows (final return, mean with its bootstrap interval) and the summary JSON."""
    from experiments.studies.statistics import mean_interval

    rows, summary = [], {}
    for (env, algo), rs in groups.items():
        n = min(len(r["eval_return"]) for r in rs)
        final = np.array([r["final_return"] for r in rs])
        mean, low, high = mean_interval(final)
        threshold = THRESHOLDS.get(env)
        reached = [episodes_to_reach(r, threshold) for r in rs] if threshold else []
        rows.append(
            [
                env,
                algo,
                rs[0]["d"],
                rs[0]["K"],
                len(rs),
                int(rs[0]["episodes"][n - 1]),
                f"{mean:.1f} [{low:.1f}, {high:.1f}]",
                f"{final.min():.1f} / {final.max():.1f}",
                _reached_cell(threshold, reached),
                MANIA.get(env, "-"),
            ]
        )
        summary[f"{env},{algo}"] = {
            "final": final.tolist(),
            "mean": mean,
            "ci95": [low, high],
            "threshold": threshold,
            "episodes_to_threshold": reached,
        }
    return rows, summary


def report(cfg: Config, results: dict[str, dict], outdir: Path) -> None:
    """Writes ``linear_policies.png``, ``linear_policies.md`` and the summary JSON.

    Args:
        cfg: the config.
        results: run id -> result of `run()`; nothing is written when no run of ``cfg.envs``
            and ``cfg.algos`` has one.
        outdir: where to write.
    """
    groups = _by_env_algo(cfg, results)
    if not groups:
        return
    _figure(cfg, groups, outdir / "linear_policies.png")
    rows, summary = _finals(groups)
    headers = ["env", "algorithm", "d", "K", "seeds", "episodes"]
    text = write_table(
        outdir / "linear_policies.md",
        [
            *headers,
            "final return, mean [95% CI]",
            "min / max",
            "reached the threshold ("
            + ", ".join(f"{e} {THRESHOLDS[e]:g}" for e in cfg.envs if e in THRESHOLDS)
            + "): seeds; episodes",
            "Mania et al. (2018)",
        ],
        rows,
        title=(
            f"Linear policies: return of the mean policy after {cfg.iterations} iterations "
            f"(eps = {cfg.eps}, sigma0 = {cfg.sigma0}, horizon {cfg.horizon})"
        ),
    )
    write_text(outdir / "linear_policies_summary.json", json.dumps(summary, indent=2))
    print(text)
