r"""Where a hard trust region should pay: PPO and PPO-Proj under larger steps.

PPO bounds its update only through the clipped surrogate, which stops the gradient of a sample
once its probability ratio leaves $[1-\epsilon_{clip}, 1+\epsilon_{clip}]$ but does not stop the
parameters from moving; with a larger learning rate or more epochs per rollout the policy can
move far from the one that collected the data. [`PPOProj`][rl.ppo_proj.PPOProj] bounds
$\mathrm{KL}(\pi_{new}(\cdot|s)\|\pi_{old}(\cdot|s)) \le \epsilon$ in every state (Sec. 3 of
Akrour, Peters and Neumann, "Constraint-Space Projection Direct Policy Search", and TRPL's
loss). This study trains both, with the Appendix B setting
(``experiments.studies.appendix_b``: rl-zoo3's MuJoCo PPO hyper-parameters,
``VecNormalize``, the ``-Inq`` entropy schedule for PPO-Proj), in a grid of cells, each a
learning-rate scale (times the base ``learning_rate``) and a number of epochs per rollout, and
asks: does PPO degrade where PPO-Proj does not?

The report (``trust_region_sensitivity.md`` and ``.png``) gives per cell the final return's
interquartile mean over seeds with its 95% stratified-bootstrap interval, the probability that a
PPO-Proj run ends above a PPO run, the probability that each algorithm's base cell (scale 1, the
base epochs) ends above the cell (above 0.5: the cell degrades it), and how far the acting
policy moved per iteration on the states of the next rollout (the worst iteration's 99th
percentile and maximum of the per-state KL, as multiples of PPO-Proj's $\epsilon$; measured the
same way for both by [`EntropyMetricsCallback`][rl.callbacks.EntropyMetricsCallback]).

    python -m experiments configs/trust_region_sensitivity.yaml --workers 2
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from experiments.runner import Run
from experiments.studies import appendix_b
from experiments.studies.plotting import markdown_table, save_figure, write_text
from experiments.studies.sb3_variants import (
    VARIANT_NAMES,
    drift_rows,
    ppo_proj_kl_bound,
    variant,
    worst_iteration,
)

__all__ = ["Config", "report", "run", "runs"]


@dataclass
class Config:
    """Settings of the sensitivity study; the rest of the SB3 setting is `appendix_b.Config`'s.

    Attributes:
        envs: gymnasium ids of the tasks.
        algos: variants, a subset of
            [`VARIANT_NAMES`][experiments.studies.sb3_variants.VARIANT_NAMES].
        seeds: one run per (cell, env, algo, seed).
        cells: ``[learning-rate scale, n_epochs]`` pairs, scale ``> 0``, epochs ``>= 1``; the
            first is the base cell the others are compared with.
        total_timesteps: environment steps per run, ``>= 1``.
        ppo: keyword arguments of SB3's ``PPO`` (and of PPO-Proj), plus ``n_envs``; each cell
            multiplies its ``learning_rate`` and sets its ``n_epochs``.
        ppo_proj: extra keyword arguments of PPO-Proj (e.g. ``kl_bound``).
        normalize: ``VecNormalize`` on observations and rewards.
        entropy_end_std_ratio: end of the ``-Inq`` entropy schedule (see `appendix_b.Config`).
        final_window: iterations averaged for a run's final return, ``>= 1``.
        save_model: save each run's model beside its TensorBoard logs.
        bootstrap_reps: resamples of the stratified bootstrap in the report.
    """

    envs: list[str] = field(default_factory=lambda: ["Hopper-v5"])
    algos: list[str] = field(default_factory=lambda: ["PPO", "PPO-Proj"])
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    cells: list[list[float]] = field(default_factory=lambda: [[1, 10], [3, 10], [10, 10], [1, 30]])
    total_timesteps: int = 200_000
    ppo: dict[str, Any] = field(default_factory=appendix_b._zoo_ppo)
    ppo_proj: dict[str, Any] = field(default_factory=dict)
    normalize: bool = True
    entropy_end_std_ratio: float = 0.5
    final_window: int = 10
    save_model: bool = False
    bootstrap_reps: int = 2000

    def __post_init__(self) -> None:
        if any(variant(a).base != "ppo" for a in self.algos if a in VARIANT_NAMES):
            raise ValueError(f"algos must be PPO variants, got {self.algos}")
        if not self.cells:
            raise ValueError("cells must not be empty")
        for cell in self.cells:
            if (
                len(cell) != 2
                or not float(cell[0]) > 0
                or int(cell[1]) != cell[1]
                or int(cell[1]) < 1
            ):
                raise ValueError(
                    f"each cell must be [learning-rate scale > 0, n_epochs >= 1], got {cell}"
                )
        if len({_cell_key(c) for c in self.cells}) != len(self.cells):
            raise ValueError(f"cells must be distinct, got {self.cells}")
        self.cells = [[float(s), int(e)] for s, e in self.cells]
        if "learning_rate" in self.ppo and not isinstance(self.ppo["learning_rate"], int | float):
            raise ValueError("ppo.learning_rate must be a number (each cell scales it)")
        sub_config(self, self.cells[0])  # validates the rest


def _cell_key(cell: list[float]) -> tuple[float, int]:
    return float(cell[0]), int(cell[1])


def _cell_label(cfg: Config, cell: tuple[float, int]) -> str:
    lr = cfg.ppo.get("learning_rate", 3e-4) * cell[0]
    return f"lr x{cell[0]:g} ({lr:.2g}), {cell[1]} epochs"


def sub_config(cfg: Config, cell: list[float] | tuple[float, int]) -> appendix_b.Config:
    """The Appendix B config of one cell."""
    scale, epochs = _cell_key(list(cell))
    ppo = dict(cfg.ppo)
    ppo["learning_rate"] = float(ppo.get("learning_rate", 3e-4)) * scale
    ppo["n_epochs"] = epochs
    return appendix_b.Config(
        envs=list(cfg.envs),
        algos=list(cfg.algos),
        seeds=list(cfg.seeds),
        total_timesteps=cfg.total_timesteps,
        ppo=ppo,
        ppo_env={},
        ppo_proj=dict(cfg.ppo_proj),
        normalize=cfg.normalize,
        entropy_end_std_ratio=cfg.entropy_end_std_ratio,
        final_window=cfg.final_window,
        save_model=cfg.save_model,
    )


RESULT_KEYS: tuple[str, ...] = ("lr_scale", "n_epochs", *appendix_b.RESULT_KEYS, "kl_next_max")
"""The keys of a result that the report reads (a record without one is rerun)."""


def runs(cfg: Config) -> list[Run]:
    """One run per (cell, env, algo, seed), seed first; ids like
    ``lr_scale=3.0,n_epochs=10,env=Hopper-v5,algo=PPO,seed=0``."""
    return [
        Run.make(seed, lr_scale=scale, n_epochs=epochs, env=env, algo=algo)
        for seed in cfg.seeds
        for scale, epochs in map(_cell_key, cfg.cells)
        for env in cfg.envs
        for algo in cfg.algos
    ]


def run(cfg: Config, run: Run, writer: Any, checkpoint_dir: str | None = None) -> dict[str, Any]:
    """One Appendix B run (see `appendix_b.run()`) in the run's cell; the result also has
    ``lr_scale``, ``n_epochs`` and the per-iteration ``kl_next_mean``, ``kl_next_p99`` and
    ``kl_next_max`` of the acting policy."""
    cell = (float(run.params["lr_scale"]), int(run.params["n_epochs"]))
    inner = Run.make(run.seed, env=run.params["env"], algo=run.params["algo"])
    result = appendix_b.run(sub_config(cfg, cell), inner, writer, checkpoint_dir)
    return {"lr_scale": cell[0], "n_epochs": cell[1], **result}


# --- report -----------------------------------------------------------------------------------

_Cells = dict[tuple[float, int, str, str], list[dict]]
"""(scale, epochs, env, algo) -> its results, in seed order."""


def _group(cfg: Config, results: dict[str, dict]) -> _Cells:
    out: _Cells = {}
    for r in runs(cfg):
        res = results.get(r.id)
        if res is not None:
            key = (float(r.params["lr_scale"]), int(r.params["n_epochs"]), r.params["env"])
            out.setdefault((*key, r.params["algo"]), []).append(res)
    return out


def _finals(group: _Cells, cell: tuple[float, int], env: str, algo: str) -> list[float]:
    return [r["final_return"] for r in group.get((*cell, env, algo), [])]


def _returns_text(cfg: Config, group: _Cells, env: str, cells: list[tuple[float, int]]) -> str:
    from experiments.studies.statistics import interquartile_means

    headers = ["cell", *(f"{a}: IQM [95% CI] (n)" for a in cfg.algos)]
    pairs = [(x, y) for x in cfg.algos for y in cfg.algos if x != y and y in variant(x).baselines]
    headers += [f"P({x} > {y})" for x, y in pairs]
    base = cells[0]
    headers += [f"{a}: P(base > cell)" for a in cfg.algos]
    rows = []
    for cell in cells:
        row: list[Any] = [_cell_label(cfg, cell)]
        for algo in cfg.algos:
            finals = _finals(group, cell, env, algo)
            if not finals:
                row.append("n/a")
                continue
            ((p, lo, hi),) = interquartile_means({algo: [finals]}, cfg.bootstrap_reps)[algo]
            row.append(f"{p:.0f} [{lo:.0f}, {hi:.0f}] (n={len(finals)})")
        for x, y in pairs:
            pair = (_finals(group, cell, env, x), _finals(group, cell, env, y))
            row.append(_probability(cfg, *pair))
        for algo in cfg.algos:
            pair = (_finals(group, base, env, algo), _finals(group, cell, env, algo))
            row.append("(base)" if cell == base else _probability(cfg, *pair))
        rows.append(row)
    return (
        f"\n### {env}: final return (mean of the last {cfg.final_window} iterations)\n\n"
        "Interquartile mean over seeds with its 95% stratified-bootstrap interval; P(X > Y): "
        "the probability that a run of X ends above a run of Y in the same cell; P(base > "
        "cell): that a run in the base cell (first row) ends above one in this cell, above 0.5 "
        "where the cell degrades the algorithm (intervals from rliable's stratified bootstrap; "
        "a claim holds where the interval excludes 0.5).\n\n" + markdown_table(headers, rows)
    )


def _probability(cfg: Config, x: list[float], y: list[float]) -> str:
    """P(a run of x ends above a run of y) with its stratified-bootstrap interval, as text."""
    from experiments.studies.statistics import compare

    if not (x and y):
        return "n/a"
    (c,) = compare({"x": [x], "y": [y]}, [("x", "y")], reps=cfg.bootstrap_reps)
    return f"{c.probability:.2f} [{c.low:.2f}, {c.high:.2f}]"


def _drift_text(cfg: Config, group: _Cells, env: str, cells: list[tuple[float, int]]) -> str:
    eps = ppo_proj_kl_bound(cfg.ppo_proj)
    groups = {
        f"{_cell_label(cfg, cell)}: {algo}": group.get((*cell, env, algo), [])
        for cell in cells
        for algo in cfg.algos
    }
    return (
        f"\n### {env}: how far the acting policy moved per iteration\n\n"
        "Per-state KL(pi_k || pi_k-1) between the policies that collected two consecutive "
        "rollouts, on the later rollout's states (not trained on), in each run's worst "
        f"iteration, as multiples of PPO-Proj's eps = {eps:g}; one figure per seed.\n\n"
        + markdown_table(["cell: algo", "mean", "99th percentile", "max"], drift_rows(groups, eps))
    )


def _figure(cfg: Config, group: _Cells, cells: list[tuple[float, int]], path: Path) -> None:
    """Per task: the final return's IQM with its interval per cell and algorithm (top), and
    each run's worst-iteration maximum per-state KL over eps (bottom, log scale)."""
    from matplotlib.figure import Figure

    from experiments.studies.statistics import interquartile_means

    eps = ppo_proj_kl_bound(cfg.ppo_proj)
    colors = {a: f"C{i}" for i, a in enumerate(VARIANT_NAMES)}
    fig = Figure(figsize=(4.5 * len(cfg.envs), 6.5), layout="constrained")
    axes = fig.subplots(2, len(cfg.envs), squeeze=False)
    x = np.arange(len(cells), dtype=float)
    width = 0.8 / max(len(cfg.algos), 1)
    for j, env in enumerate(cfg.envs):
        top, bottom = axes[0, j], axes[1, j]
        for i, algo in enumerate(cfg.algos):
            shift = x + (i - (len(cfg.algos) - 1) / 2) * width
            for k, cell in enumerate(cells):
                finals = _finals(group, cell, env, algo)
                if not finals:
                    continue
                ((p, lo, hi),) = interquartile_means({algo: [finals]}, cfg.bootstrap_reps)[algo]
                top.errorbar(
                    shift[k], p, yerr=[[p - lo], [hi - p]], fmt="o", color=colors[algo], capsize=3
                )
                top.scatter([shift[k]] * len(finals), finals, s=8, color=colors[algo], alpha=0.4)
                worst = worst_iteration(group.get((*cell, env, algo), []), "kl_next_max", eps)
                bottom.scatter([shift[k]] * len(worst), worst, s=14, color=colors[algo])
            top.plot([], [], "o", color=colors[algo], label=algo)
        bottom.axhline(1.0, color="k", lw=0.8, ls="--")
        bottom.set_yscale("log")
        for ax in (top, bottom):
            ax.set_xticks(x, [f"lr x{c[0]:g}\n{c[1]} ep." for c in cells])
            ax.grid(True, alpha=0.3)
        top.set_title(f"{env}, {cfg.total_timesteps} steps")
        top.set_ylabel("final return (IQM, 95% CI; dots: runs)")
        bottom.set_ylabel("worst iteration: max per-state KL / eps")
    axes[0, 0].legend(fontsize="small")
    save_figure(fig, path)


def report(cfg: Config, results: dict[str, dict], outdir: Path) -> None:
    """Writes ``trust_region_sensitivity.md`` (per task: the final-return table with the
    claims, and how far the acting policies moved) and ``trust_region_sensitivity.png``, and
    prints the text.

    Args:
        cfg: the config.
        results: run id -> result of `run()` (a partial set is fine).
        outdir: where to write.
    """
    group = _group(cfg, results)
    cells = [_cell_key(c) for c in cfg.cells]
    cells = [c for c in cells if any(k[:2] == c for k in group)]
    text = (
        f"# Trust-region sensitivity: {', '.join(cfg.algos)} at {cfg.total_timesteps} steps, "
        f"{len(cfg.seeds)} seeds per cell\n"
    )
    for env in cfg.envs:
        if any(k[2] == env for k in group):
            text += _returns_text(cfg, group, env, cells)
            text += _drift_text(cfg, group, env, cells)
    _figure(cfg, group, cells, outdir / "trust_region_sensitivity.png")
    write_text(outdir / "trust_region_sensitivity.md", text)
    print(text)
