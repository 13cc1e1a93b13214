r"""Where exploration matters: the Fig. 2 comparison on BitFlip with 4, 6 and 8 bits.

The five variants of Sec. 7 (and the ``-Inq`` variants per soft-max projection) are trained as in
[`fig2`][experiments.studies.fig2] on BitFlip with each ``n_bits`` in ``bits`` and an episode of
``cycles`` right-to-left cycles, ``2 n_bits`` steps each (the horizons for which that cycle is
optimal, see [`bitflip`][rl.envs.bitflip]). A few seeds per cell; the report gives, per number of
bits, the final return's IQM beside the optimum and the probability that each ``-Inq`` variant
ends above its base algorithm, with stratified-bootstrap intervals, as ``bitflip_sensitivity.md``
and ``bitflip_sensitivity.png``.

    python -m experiments configs/bitflip_sensitivity.yaml --workers 2
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from experiments.runner import Run
from experiments.studies import fig2
from experiments.studies.plotting import save_figure, write_text
from experiments.studies.sb3_variants import ALGOS

__all__ = ["Config", "report", "run", "runs"]


@dataclass
class Config:
    """Settings of the sensitivity study; the SB3 settings are those of `fig2.Config`.

    Attributes:
        bits: the numbers of bits (and actions), each in [2, 20].
        cycles: episode length in right-to-left cycles of ``2 n_bits`` steps, >= 1.
        algos: the variants, a subset of `ALGOS`.
        seeds: one run per (bits, variant, seed).
        projections: the ``-Inq`` variants' soft-max projections (keys of `fig2.PROJECTIONS`).
        total_timesteps: environment steps per run.
        n_envs: environments per run.
        trpo: keyword arguments of ``TRPO``.
        ppo: keyword arguments of ``PPO``.
        bonus_ent_coef: ``ent_coef`` of ``PPO-BonusEnt``.
        final_window: iterations averaged for a run's final return.
        bootstrap_reps: resamples of the stratified bootstrap in the report.
    """

    bits: list[int] = field(default_factory=lambda: [4, 6, 8])
    cycles: int = 5
    algos: list[str] = field(default_factory=lambda: list(ALGOS))
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    projections: list[str] = field(default_factory=lambda: ["tempered"])
    total_timesteps: int = 204_800
    n_envs: int = 8
    trpo: dict[str, Any] = field(default_factory=lambda: {"n_steps": 256})
    ppo: dict[str, Any] = field(default_factory=lambda: {"n_steps": 256})
    bonus_ent_coef: float = 0.01
    final_window: int = 5
    bootstrap_reps: int = 2000

    def __post_init__(self) -> None:
        if not self.bits or any(not 2 <= n <= 20 for n in self.bits):
            raise ValueError(f"bits must be a non-empty list of ints in [2, 20], got {self.bits}")
        if self.cycles < 1:
            raise ValueError(f"cycles must be >= 1, got {self.cycles}")
        for n in self.bits:
            fig2_config(self, n)  # validates the rest


def fig2_config(cfg: Config, n_bits: int) -> fig2.Config:
    """The Fig. 2 config of one cell: ``n_bits`` bits, ``cycles * 2 n_bits`` steps."""
    return fig2.Config(
        algos=list(cfg.algos),
        seeds=list(cfg.seeds),
        n_bits=n_bits,
        max_steps=2 * n_bits * cfg.cycles,
        total_timesteps=cfg.total_timesteps,
        n_envs=cfg.n_envs,
        trpo=dict(cfg.trpo),
        ppo=dict(cfg.ppo),
        bonus_ent_coef=cfg.bonus_ent_coef,
        entropy_end=0.0,
        projections=list(cfg.projections),
        final_window=cfg.final_window,
        bootstrap_reps=cfg.bootstrap_reps,
    )


RESULT_KEYS: tuple[str, ...] = ("bits", *fig2.RESULT_KEYS)
"""The keys of a result that the report reads (a record without one is rerun)."""


def runs(cfg: Config) -> list[Run]:
    """The Fig. 2 runs of every number of bits, ids prefixed with ``bits=N,``."""
    out = []
    for n in cfg.bits:
        for r in fig2.runs(fig2_config(cfg, n)):
            out.append(Run(f"bits={n},{r.id}", r.seed, {"bits": n, **r.params}))
    return out


def run(cfg: Config, run: Run, writer: Any) -> dict[str, Any]:
    """One Fig. 2 run (see `fig2.run()`) on ``run.params["bits"]`` bits."""
    sub = fig2_config(cfg, int(run.params["bits"]))
    inner = dataclasses.replace(run, id=run.id.split(",", 1)[1])
    return {"bits": int(run.params["bits"]), **fig2.run(sub, inner, writer)}


def _cell_text(cfg: Config, n: int, results: dict[str, dict], curves: dict[str, list]) -> str:
    """The tables of ``n`` bits (final return IQM per variant, the claims); appends each
    variant's IQM over the optimum, with its interval, to ``curves``. Empty without runs."""
    from experiments.studies.plotting import markdown_table
    from experiments.studies.statistics import comparison_table, interquartile_means
    from rl.envs.bitflip import optimal_return

    sub = fig2_config(cfg, n)
    prefix = f"bits={n},"
    cell = {rid.removeprefix(prefix): res for rid, res in results.items() if rid.startswith(prefix)}
    by_variant = fig2._by_variant(sub, cell)
    if not by_variant:
        return ""
    optimum = optimal_return(n, sub.max_steps)
    finals = {k: [[r["final_return"] for r in v]] for k, v in by_variant.items()}
    iqm = interquartile_means(finals, reps=cfg.bootstrap_reps)
    rows = []
    for label, values in iqm.items():
        point, low, high = values[0]
        rows.append([label, len(by_variant[label]), f"{point:.1f} [{low:.1f}, {high:.1f}]"])
        curves.setdefault(label, []).append((n, point / optimum, low / optimum, high / optimum))
    text = f"\n### {n} bits, {sub.max_steps} steps (optimum {optimum:g})\n\n"
    text += markdown_table(["variant", "seeds", "final return IQM [95% CI]"], rows)
    comparisons = fig2.claims(sub, by_variant)
    if comparisons:
        headers, claim_rows = comparison_table(comparisons)
        text += "\n" + markdown_table(headers, claim_rows)
    return text


def _figure(cfg: Config, curves: dict[str, list], path: Path) -> None:
    """``bitflip_sensitivity.png``: each variant's final return over the optimum (IQM with its
    interval) against the number of bits."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5, 4.2), layout="constrained")
    ax = fig.subplots()
    for i, (label, points) in enumerate(curves.items()):
        x, y, lo, hi = (np.asarray(v, dtype=float) for v in zip(*points, strict=True))
        ax.errorbar(x + 0.06 * (i - len(curves) / 2), y, [y - lo, hi - y], marker="o", label=label)
    ax.axhline(1.0, color="k", ls="--", lw=0.8)
    ax.set_xlabel("bits")
    ax.set_ylabel("final return / optimum (IQM, 95% CI)")
    ax.set_xticks(sorted(cfg.bits))
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="x-small")
    save_figure(fig, path)


def report(cfg: Config, results: dict[str, dict], outdir: Path) -> None:
    """Writes ``bitflip_sensitivity.md`` (per number of bits: IQM of the final return and the
    probabilities of improvement) and ``bitflip_sensitivity.png`` (final return over the
    optimum, per variant, against the number of bits), and prints the tables."""
    text = (
        f"## BitFlip sensitivity: final return (mean of the last {cfg.final_window} iterations), "
        f"{cfg.total_timesteps} steps per run, episodes of {cfg.cycles} cycles\n"
    )
    curves: dict[str, list[tuple[int, float, float, float]]] = {}
    for n in cfg.bits:
        text += _cell_text(cfg, n, results, curves)
    write_text(outdir / "bitflip_sensitivity.md", text)
    _figure(cfg, curves, outdir / "bitflip_sensitivity.png")
    print(text)
