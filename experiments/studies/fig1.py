r"""Fig. 1: ProjectionPS, REPS and MORE on 11 random smooth 2-D functions (Sec. 5).

Setting (defaults of `Config`, repeated in ``configs/fig1.yaml``):

* the 11 functions of [`fig1_functions()`][rl.envs.toy_functions.fig1_functions] (seeds 0..10, sums
  of 6 random Gaussian bumps, noise-free), sampled once and shared by every algorithm and
  hyper-parameter; the initial search distribution ``N(0, I)``
  ([`fig1_initial_distribution()`][rl.envs.toy_functions.fig1_initial_distribution]);
* K = 27, 9, 6 and 3 samples per iteration, 100 iterations, KL bound eps = 0.1;
* a small sweep per algorithm: ProjectionPS over beta x lr (beta < eps, as the projection
  requires), MORE over beta x ridge (beta also inf, the KL bound alone), REPS over
  the weighted-ML covariance estimate (maximum likelihood or unbiased). One run is one
  (algorithm, K, hyper-parameters) on all 11 functions at once (a batch of 11 independent
  search distributions), with the same sampling seed for every run.

The return of iteration t is the exact expected value $\mathbb E_{\pi_t}[f]$ of the search
distribution (closed form for Gaussian bumps, `expected_value()`), t = 0..100.
As in the paper, returns are mapped to [0, 1] per function with the minimum and maximum reached
for that function across all algorithms, hyper-parameters, sample counts and iterations.

For each (algorithm, K) the hyper-parameter shown is the one with the highest mean normalized
return at the last iteration (mean over the 11 functions); this selection uses the same runs it
reports, for every algorithm alike. The report draws ``fig1.png``: row 1, the average
normalized return per iteration (one column per K, mean +/- std over the functions); rows 2-3,
the KL between successive distributions of two runs (functions 0 and 1) with eps as a dashed
line. ``fig1.md`` holds the final normalized returns (mean +/- std over the 11 functions) per
algorithm and K, the largest KL and entropy loss per algorithm, the whole sweep, and a check of
the paper's claims; ``fig1_summary.json`` the same numbers.

    python -m experiments configs/fig1.yaml --workers 2

The module reads top to bottom: config, runs, the search loop, then the report (figure, tables,
claims).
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
from experiments.studies.plotting import (
    format_mean_std,
    plot_mean_std,
    save_figure,
    write_table,
    write_text,
)
from rl.envs.toy_functions import (
    FIG1_SEEDS,
    ToyFunctions,
    fig1_initial_distribution,
    random_toy_functions,
)
from rl.search import MORE, REPS, ProjectionPS

__all__ = ["ALGOS", "Config", "make_algorithm", "report", "run", "runs"]

ALGOS: tuple[str, ...] = ("ProjectionPS", "REPS", "MORE")


@dataclass
class Config:
    """Settings of the Fig. 1 experiment.

    Attributes:
        algos: algorithms to run, a subset of ``ALGOS``.
        sample_counts: samples per iteration K (one column each).
        iterations: updates per run.
        eps: the KL bound of every algorithm.
        function_seeds: seeds of the objective functions (default: the 11 of Fig. 1).
        noise_std: observation noise of the functions (0: noise-free).
        seed: sampling seed, the same for every run (common random numbers).
        projection_betas: ProjectionPS entropy bounds (each in ``[0, eps)``).
        projection_lrs: ProjectionPS Adam learning rates.
        projection_steps: ProjectionPS gradient steps per update.
        projection_exact: ProjectionPS projections: the closed form of Sec. 3 (False) and/or the
            exact-boundary variant (True, ``GaussianEntropyKLProjection(exact=True)``).
        more_betas: MORE entropy bounds (``inf``: KL bound only; MORE, unlike the projection,
            accepts beta >= eps).
        more_ridges: MORE ridge penalties of the quadratic model.
        reps_unbiased: REPS covariance estimates (False: maximum likelihood, True: unbiased).
        kl_runs: the two functions (indices) whose KL per iteration rows 2-3 show.
    """

    algos: list[str] = field(default_factory=lambda: list(ALGOS))
    sample_counts: list[int] = field(default_factory=lambda: [27, 9, 6, 3])
    iterations: int = 100
    eps: float = 0.1
    function_seeds: list[int] = field(default_factory=lambda: list(FIG1_SEEDS))
    noise_std: float = 0.0
    seed: int = 0
    projection_betas: list[float] = field(default_factory=lambda: [0.02, 0.05, 0.09])
    projection_lrs: list[float] = field(default_factory=lambda: [0.01, 0.03])
    projection_steps: int = 100
    projection_exact: list[bool] = field(default_factory=lambda: [False])
    more_betas: list[float] = field(default_factory=lambda: [0.02, 0.05, 0.09, math.inf])
    more_ridges: list[float] = field(default_factory=lambda: [1e-6, 1e-3, 1e-1])
    reps_unbiased: list[bool] = field(default_factory=lambda: [False, True])
    kl_runs: list[int] = field(default_factory=lambda: [0, 1])

    def __post_init__(self) -> None:
        bad = [a for a in self.algos if a not in ALGOS]
        if not self.algos or bad:
            raise ValueError(f"algos must be a non-empty subset of {list(ALGOS)}, got {self.algos}")
        if not self.sample_counts or any(k < 2 for k in self.sample_counts):
            raise ValueError(f"sample_counts must be ints >= 2, got {self.sample_counts}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if not self.eps > 0:
            raise ValueError(f"eps must be > 0, got {self.eps}")
        if not self.function_seeds:
            raise ValueError("function_seeds must not be empty")
        if any(not 0 <= b < self.eps for b in self.projection_betas) or not self.projection_betas:
            raise ValueError(f"projection_betas must be in [0, eps), got {self.projection_betas}")
        if not self.projection_lrs or any(lr <= 0 for lr in self.projection_lrs):
            raise ValueError(f"projection_lrs must be > 0, got {self.projection_lrs}")
        if not self.projection_exact:
            raise ValueError("projection_exact must not be empty")
        if self.projection_steps < 1:
            raise ValueError(f"projection_steps must be >= 1, got {self.projection_steps}")
        if not self.more_betas or any(b < 0 for b in self.more_betas):
            raise ValueError(f"more_betas must be >= 0, got {self.more_betas}")
        if not self.more_ridges or any(r <= 0 for r in self.more_ridges):
            raise ValueError(f"more_ridges must be > 0, got {self.more_ridges}")
        if not self.reps_unbiased:
            raise ValueError("reps_unbiased must not be empty")
        n = len(self.function_seeds)
        if len(self.kl_runs) != 2 or any(not 0 <= i < n for i in self.kl_runs):
            raise ValueError(
                f"kl_runs must be two function indices in [0, {n}), got {self.kl_runs}"
            )


def _grid(cfg: Config, algo: str) -> list[dict[str, Any]]:
    if algo == "ProjectionPS":
        return [
            {"beta": b, "lr": lr, "exact": x}
            for b in cfg.projection_betas
            for lr in cfg.projection_lrs
            for x in cfg.projection_exact
        ]
    if algo == "MORE":
        return [{"beta": b, "ridge": r} for b in cfg.more_betas for r in cfg.more_ridges]
    return [{"unbiased": u} for u in cfg.reps_unbiased]


def runs(cfg: Config) -> list[Run]:
    """One run per (algorithm, K, hyper-parameters), each over all functions at once."""
    return [
        Run.make(cfg.seed, algo=algo, K=k, **hp)
        for k in cfg.sample_counts
        for algo in cfg.algos
        for hp in _grid(cfg, algo)
    ]


def make_algorithm(
    cfg: Config, algo: str, hp: dict[str, Any], mean: torch.Tensor, cov: torch.Tensor, seed: int
) -> ProjectionPS | REPS | MORE:
    """The search algorithm of one run, for the batch of initial distributions ``mean, cov``."""
    if algo == "ProjectionPS":
        return ProjectionPS(
            mean,
            cov,
            eps=cfg.eps,
            beta=float(hp["beta"]),
            lr=float(hp["lr"]),
            steps=cfg.projection_steps,
            exact=bool(hp["exact"]),
            seed=seed,
        )
    if algo == "MORE":
        return MORE(
            mean, cov, eps=cfg.eps, beta=float(hp["beta"]), ridge=float(hp["ridge"]), seed=seed
        )
    return REPS(mean, cov, eps=cfg.eps, unbiased=bool(hp["unbiased"]), seed=seed)


@dataclass
class SearchTrace:
    """What one search run records per iteration, for a batch of B functions.

    Attributes:
        returns: exact expected return of each iteration's distribution ``[T + 1, B]``.
        kl: KL between successive distributions ``[T, B]``.
        entropy_loss: entropy lost per update ``[T, B]``.
        seconds: time per update of the whole batch (sampling, evaluation, update).
        diagnostics: per-update means of the algorithm's own diagnostics (``iterations``,
            ``fallback``, ``ess``, ``best_step``, where it reports them).
    """

    returns: torch.Tensor
    kl: torch.Tensor
    entropy_loss: torch.Tensor
    seconds: float
    diagnostics: dict[str, list[float]]


def search_trace(
    searcher: ProjectionPS | REPS | MORE,
    fns: ToyFunctions,
    k: int,
    iterations: int,
    writer: Any = None,
) -> SearchTrace:
    """The Fig. 1 loop: ``iterations`` ask/tell updates with ``k`` samples on every function.

    Args:
        searcher: a batched search algorithm over ``fns.batch_size`` distributions.
        fns: the objective functions (one per batch element).
        k: samples per iteration.
        iterations: number of updates.
        writer: TensorBoard ``SummaryWriter`` or None (mean return, largest KL and entropy loss).

    Returns:
        The `SearchTrace`.
    """
    returns = [fns.expected_value(searcher.mean, searcher.cov)]
    kls, losses, extra = [], [], {}
    total = 0.0
    for it in range(iterations):
        start = time.perf_counter()
        theta = searcher.ask(k)
        info = searcher.tell(theta, fns(theta))
        total += time.perf_counter() - start
        returns.append(fns.expected_value(searcher.mean, searcher.cov))
        kls.append(info["kl"])
        losses.append(info["entropy_loss"])
        for key in ("iterations", "fallback", "ess", "best_step"):
            if key in info:
                extra.setdefault(key, []).append(info[key].double().mean().item())
        if writer is not None:
            writer.add_scalar("return/mean", returns[-1].mean().item(), it + 1)
            writer.add_scalar("kl/max", info["kl"].max().item(), it + 1)
            writer.add_scalar("entropy_loss/max", info["entropy_loss"].max().item(), it + 1)
    return SearchTrace(
        torch.stack(returns), torch.stack(kls), torch.stack(losses), total / iterations, extra
    )


RESULT_KEYS: tuple[str, ...] = (
    "algo",
    "K",
    "hp",
    "returns",
    "kl",
    "max_kl",
    "max_entropy_loss",
    "seconds_per_update",
)
"""The keys of a result that the report reads (a record without one is rerun)."""


def run(cfg: Config, run: Run, writer: Any) -> dict[str, Any]:
    """Runs one algorithm with one K and hyper-parameter setting on all functions.

    Returns:
        ``algo``, ``K``, ``hp``; per function (lists of length B): ``returns`` ``[T+1][B]`` (the
        exact expected return of each iteration's distribution), ``kl`` and ``entropy_loss``
        ``[T][B]`` (between successive distributions); ``max_kl``, ``max_entropy_loss``,
        ``seconds_per_update`` and the algorithm's mean diagnostics.
    """
    params = dict(run.params)
    algo, k = params.pop("algo"), int(params.pop("K"))
    fns = random_toy_functions(cfg.function_seeds, noise_std=cfg.noise_std, noise_seed=run.seed)
    b = fns.batch_size
    mean0, cov0 = fig1_initial_distribution()
    searcher = make_algorithm(
        cfg, algo, params, mean0.expand(b, 2).clone(), cov0.expand(b, 2, 2).clone(), run.seed
    )
    trace = search_trace(searcher, fns, k, cfg.iterations, writer)
    return {
        "algo": algo,
        "K": k,
        "hp": params,
        "returns": trace.returns.tolist(),
        "kl": trace.kl.tolist(),
        "entropy_loss": trace.entropy_loss.tolist(),
        "max_kl": trace.kl.max().item(),
        "max_entropy_loss": trace.entropy_loss.max().item(),
        "optimum": fns.maximum.tolist(),
        "seconds_per_update": trace.seconds,
        "diagnostics": {key: float(np.mean(v)) for key, v in trace.diagnostics.items()},
    }


def _hp_label(hp: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in hp.items()) or "-"


def _normalize(results: dict[str, dict]) -> dict[str, np.ndarray]:
    """Per function b: (v - min_b) / (max_b - min_b) over every run and iteration; ``[T+1, B]``."""
    arrays = {rid: np.asarray(res["returns"], dtype=float) for rid, res in results.items()}
    stacked = np.concatenate(list(arrays.values()), axis=0)
    lo, hi = stacked.min(0), stacked.max(0)
    span = np.where(hi > lo, hi - lo, 1.0)
    return {rid: (a - lo) / span for rid, a in arrays.items()}


def _best(
    cfg: Config, results: dict[str, dict], norm: dict[str, np.ndarray]
) -> dict[tuple[str, int], str]:
    """(algorithm, K) -> the run id of the hyper-parameters with the highest mean normalized
    return at the last iteration."""
    best: dict[tuple[str, int], str] = {}
    for algo in cfg.algos:
        for k in cfg.sample_counts:
            cands = [rid for rid, r in results.items() if r["algo"] == algo and r["K"] == k]
            if cands:
                best[(algo, k)] = max(cands, key=lambda rid: norm[rid][-1].mean())
    return best


def _figure(
    cfg: Config,
    results: dict[str, dict],
    norm: dict[str, np.ndarray],
    best: dict[tuple[str, int], str],
    ks: list[int],
    algos: list[str],
    path: Path,
) -> None:
    """``fig1.png``: row 1 the normalized return per iteration of the shown runs (one column per
    K), rows 2-3 the KL between successive distributions on the functions ``cfg.kl_runs``."""
    from matplotlib.figure import Figure

    colors = {a: f"C{i}" for i, a in enumerate(ALGOS)}
    fig = Figure(figsize=(3.6 * len(ks), 8.5), layout="constrained")
    axes = fig.subplots(3, len(ks), squeeze=False)
    for j, k in enumerate(ks):
        shown = [(algo, best[(algo, k)]) for algo in algos if (algo, k) in best]
        ax = axes[0, j]
        for algo, rid in shown:
            curves = norm[rid].T  # [B, T+1]
            label = f"{algo} ({_hp_label(results[rid]['hp'])})"
            plot_mean_std(ax, np.arange(curves.shape[1]), curves, label=label, color=colors[algo])
        ax.set_title(f"K = {k} samples / iteration")
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel("iteration")
        ax.legend(fontsize="x-small", loc="lower right")
        for row, fn in zip((1, 2), cfg.kl_runs, strict=True):
            ax = axes[row, j]
            for algo, rid in shown:
                kl = np.asarray(results[rid]["kl"], dtype=float)[:, fn]
                ax.plot(np.arange(1, kl.shape[0] + 1), kl, color=colors[algo], label=algo, lw=1)
            ax.axhline(cfg.eps, color="k", ls="--", lw=0.8, label="eps")
            ax.set_yscale("log")
            ax.set_title(f"KL(pi_t || pi_t-1), function {fn}", fontsize="small")
            ax.set_xlabel("iteration")
        for row in range(3):
            axes[row, j].grid(True, alpha=0.3)
    axes[0, 0].set_ylabel("normalized return (mean ± std)")
    axes[1, 0].set_ylabel("KL between successive distributions")
    axes[2, 0].set_ylabel("KL between successive distributions")
    axes[1, 0].legend(fontsize="x-small")
    save_figure(fig, path)


def _main_table(
    cfg: Config,
    results: dict[str, dict],
    finals: dict[tuple[str, int], np.ndarray],
    best: dict[tuple[str, int], str],
    ks: list[int],
    algos: list[str],
    path: Path,
) -> str:
    """Writes ``fig1_main.md`` (final normalized return per algorithm and K, the largest KL and
    entropy loss, the time per update) and returns its text."""
    rows = []
    for algo in algos:
        row: list[Any] = [algo]
        for k in ks:
            row.append(format_mean_std(finals[(algo, k)], ".3f") if (algo, k) in finals else "n/a")
        chosen = [results[best[(algo, k)]] for k in ks if (algo, k) in best]
        every = [r for r in results.values() if r["algo"] == algo]
        row += [
            max(r["max_kl"] for r in chosen),
            max(r["max_kl"] for r in every),
            max(r["max_entropy_loss"] for r in every),
            1e3 * float(np.mean([r["seconds_per_update"] for r in every])),
        ]
        rows.append(row)
    headers = [
        "algorithm",
        *[f"K={k}" for k in ks],
        "max KL (shown)",
        "max KL (all hp)",
        "max entropy loss (all hp)",
        f"ms / update (B={len(cfg.function_seeds)})",
    ]
    return write_table(
        path,
        headers,
        rows,
        title=(
            f"Fig. 1: final normalized return after {cfg.iterations} iterations "
            f"(mean ± std over {len(cfg.function_seeds)} functions), eps = {cfg.eps}"
        ),
        floatfmt=".4g",
    )


def _sweep_table(
    results: dict[str, dict],
    norm: dict[str, np.ndarray],
    best: dict[tuple[str, int], str],
    path: Path,
) -> str:
    """Writes ``fig1_sweep.md`` (every run of the sweep, the shown ones starred) and returns its
    text."""
    rows = [
        [
            r["algo"],
            r["K"],
            _hp_label(r["hp"]),
            format_mean_std(norm[rid][-1], ".3f"),
            float(norm[rid].mean()),
            r["max_kl"],
            r["max_entropy_loss"],
            "*" if best.get((r["algo"], r["K"])) == rid else "",
        ]
        for rid, r in results.items()
    ]
    headers = ["algorithm", "K", "hyper-parameters", "final (mean ± std)", "mean over iterations"]
    return write_table(
        path,
        [*headers, "max KL", "max entropy loss", "shown"],
        rows,
        title="Whole sweep (normalized returns; * = shown in the figure)",
        floatfmt=".4g",
    )


def _summary(
    results: dict[str, dict],
    finals: dict[tuple[str, int], np.ndarray],
    best: dict[tuple[str, int], str],
    algos: list[str],
    claims: dict[str, Any],
) -> dict[str, Any]:
    """The numbers of ``fig1_summary.json``."""
    return {
        "final_normalized_return": {
            f"{a},K={k}": {
                "mean": float(v.mean()),
                "std": float(v.std()),
                "hp": results[best[(a, k)]]["hp"],
            }
            for (a, k), v in finals.items()
        },
        "max_kl": {a: max(r["max_kl"] for r in results.values() if r["algo"] == a) for a in algos},
        "max_entropy_loss": {
            a: max(r["max_entropy_loss"] for r in results.values() if r["algo"] == a) for a in algos
        },
        "claims": claims,
    }


def report(cfg: Config, results: dict[str, dict], outdir: Path) -> None:
    """Writes ``fig1.png``, ``fig1.md`` (with ``fig1_main.md`` and ``fig1_sweep.md``, its parts)
    and ``fig1_summary.json`` and prints the tables.

    Args:
        cfg: the config.
        results: run id -> result of `run()` (missing runs are left out).
        outdir: where to write.
    """
    if not results:
        return
    norm = _normalize(results)
    ks = [k for k in cfg.sample_counts if any(r["K"] == k for r in results.values())]
    algos = [a for a in cfg.algos if any(r["algo"] == a for r in results.values())]
    best = _best(cfg, results, norm)
    _figure(cfg, results, norm, best, ks, algos, outdir / "fig1.png")
    finals = {(a, k): norm[rid][-1] for (a, k), rid in best.items()}
    text = _main_table(cfg, results, finals, best, ks, algos, outdir / "fig1_main.md")
    sweep = _sweep_table(results, norm, best, outdir / "fig1_sweep.md")
    claims, summary_claims = _claims(finals, ks)
    text_all = text + "\n" + claims + "\n" + sweep
    write_text(outdir / "fig1.md", text_all)
    summary = _summary(results, finals, best, algos, summary_claims)
    write_text(outdir / "fig1_summary.json", json.dumps(summary, indent=2))
    print(text_all)


def _paired_text(finals: dict[tuple[str, int], np.ndarray], k: int, other: str) -> str:
    """ProjectionPS against ``other`` at K = k, function by function: the win counts (the
    paper's figure shows means over functions; the counts say whether a difference of the means
    holds on most functions or comes from a few) and the mean paired difference with its 95%
    bootstrap interval over the functions."""
    from experiments.studies.statistics import mean_interval

    diff = finals[("ProjectionPS", k)] - finals[(other, k)]
    wins, losses = int((diff > 1e-3).sum()), int((diff < -1e-3).sum())
    mean, low, high = mean_interval(diff)
    return (
        f"better than {other} on {wins}, worse on {losses} of {diff.size}, "
        f"mean difference {mean:+.3f} [{low:+.3f}, {high:+.3f}]"
    )


def _claims(finals: dict[tuple[str, int], np.ndarray], ks: list[int]) -> tuple[str, dict]:
    """The paper's claims on the final normalized returns, checked."""
    lines = ["## The paper's claims (final mean normalized return)", ""]
    out: dict[str, Any] = {}
    mean = {key: float(v.mean()) for key, v in finals.items()}
    for k in (3, 6):
        keys = [("ProjectionPS", k), ("REPS", k), ("MORE", k)]
        if k in ks and all(key in mean for key in keys):
            p, r, m = (mean[key] for key in keys)
            holds = p > r and p > m
            out[f"K={k}: ProjectionPS above REPS and MORE"] = holds
            pairs = [_paired_text(finals, k, other) for other in ("REPS", "MORE")]
            lines.append(
                f"- K={k}: ProjectionPS {p:.3f} vs REPS {r:.3f}, MORE {m:.3f}: "
                f"{'holds' if holds else 'does NOT hold'} (per function, by > 0.001: "
                f"{'; '.join(pairs)}; in brackets the 95% bootstrap interval over the functions)"
            )
    keys = [("ProjectionPS", 27), ("REPS", 27), ("MORE", 27)]
    if 27 in ks and all(key in mean for key in keys):
        vals = [mean[key] for key in keys]
        spread = max(vals) - min(vals)
        holds = spread <= 0.05
        out["K=27: all three within 0.05"] = holds
        lines.append(
            f"- K=27: ProjectionPS {vals[0]:.3f}, REPS {vals[1]:.3f}, MORE {vals[2]:.3f} "
            f"(spread {spread:.3f}): {'holds' if holds else 'does NOT hold'}"
        )
    if len(lines) == 2:
        lines.append("- (not checkable with this config)")
    return "\n".join(lines) + "\n", out
