"""Demo experiment: elitist random search on an ill-conditioned quadratic.

A small, real example of the runner contract (``Config``, ``runs``, ``run``, ``report``), used by
the runner's tests. It minimises

    f(x) = sum_i c_i x_i^2,    c_i = cond^(i / (dim - 1)),

from ``x_0 ~ N(0, I)``. Each iteration draws ``samples`` candidates ``x + sigma * N(0, I)`` and
moves to the best one if it lowers f. One run per (sigma, seed); the report plots the best f so
far against the iteration (mean +/- std over seeds, log scale) and tabulates the final values.

    python -m experiments configs/demo.yaml sigmas=[0.1] seeds=[0,1]
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from experiments.runner import Run
from experiments.studies.plotting import format_mean_std, save_band_plot, write_table


@dataclass
class Config:
    """Settings of the demo.

    Attributes:
        dim: dimension of x, ``>= 1``.
        cond: condition number of the quadratic, ``>= 1``.
        iters: search iterations per run, ``>= 1``.
        samples: candidates per iteration, ``>= 1``.
        sigmas: perturbation scales to compare, each ``> 0``.
        seeds: one run per seed and sigma.
    """

    dim: int = 5
    cond: float = 10.0
    iters: int = 100
    samples: int = 8
    sigmas: list[float] = field(default_factory=lambda: [0.05, 0.3])
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])

    def __post_init__(self) -> None:
        for name in ("dim", "iters", "samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.cond < 1.0:
            raise ValueError(f"cond must be >= 1, got {self.cond}")
        if not self.sigmas or any(s <= 0.0 for s in self.sigmas):
            raise ValueError(f"sigmas must be a non-empty list of values > 0, got {self.sigmas}")
        if not self.seeds:
            raise ValueError("seeds must not be empty")


def runs(cfg: Config) -> list[Run]:
    """One run per (sigma, seed); the id encodes both, e.g. ``sigma=0.05,seed=0``."""
    return [Run.make(seed, sigma=sigma) for sigma in cfg.sigmas for seed in cfg.seeds]


def run(cfg: Config, run: Run, writer: Any) -> dict[str, Any]:
    """Runs the random search once.

    Args:
        cfg: the config.
        run: carries ``seed`` and ``params["sigma"]``.
        writer: TensorBoard writer (``best_f`` per iteration) or ``None``.

    Returns:
        ``{"sigma": float, "best_f": [iters + 1 floats], "final_f": float}``.
    """
    gen = torch.Generator().manual_seed(run.seed)
    sigma = float(run.params["sigma"])
    exponents = torch.arange(cfg.dim, dtype=torch.float64) / max(cfg.dim - 1, 1)
    c = cfg.cond**exponents

    def f(x: torch.Tensor) -> torch.Tensor:
        return (c * x**2).sum(-1)

    x = torch.randn(cfg.dim, generator=gen, dtype=torch.float64)
    best = f(x)
    curve = [best.item()]
    for it in range(cfg.iters):
        cand = x + sigma * torch.randn(cfg.samples, cfg.dim, generator=gen, dtype=torch.float64)
        values = f(cand)
        i = int(torch.argmin(values))
        if values[i] < best:
            x, best = cand[i], values[i]
        curve.append(best.item())
        if writer is not None:
            writer.add_scalar("best_f", curve[-1], it + 1)
    return {"sigma": sigma, "best_f": curve, "final_f": curve[-1]}


RESULT_KEYS: tuple[str, ...] = ("sigma", "best_f", "final_f")
"""The keys of a result that the report reads (a record without one is rerun)."""


def report(cfg: Config, results: dict[str, dict], outdir: Path) -> None:
    """Writes ``demo.png`` (best f per iteration, mean +/- std over seeds) and ``demo.md``.

    Args:
        cfg: the config.
        results: run id -> result of `run()`.
        outdir: where to write.
    """
    by_sigma: dict[float, list[list[float]]] = {}
    for res in results.values():
        by_sigma.setdefault(res["sigma"], []).append(res["best_f"])
    save_band_plot(
        outdir / "demo.png",
        {f"sigma={s}": curves for s, curves in sorted(by_sigma.items())},
        xlabel="iteration",
        ylabel="best f(x) so far",
        title=f"Random search, quadratic dim={cfg.dim} cond={cfg.cond:g}",
        logy=True,
    )
    rows = [
        [s, len(curves), format_mean_std([c[-1] for c in curves])]
        for s, curves in sorted(by_sigma.items())
    ]
    text = write_table(
        outdir / "demo.md",
        ["sigma", "runs", "final f (mean ± std)"],
        rows,
        title=f"Demo: random search after {cfg.iters} iterations",
    )
    print(text)
