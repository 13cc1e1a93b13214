r"""BBOB: ProjectionPS, MORE, REPS and CMA-ES on COCO's 24 noiseless functions.

``algos`` may also name ``ProjectionPS-CSA`` and ``CAS-MORE``, the two with the entropy set by
cumulative step-size adaptation (see [`searchers`][experiments.studies.searchers]).

Setting (defaults of `Config`, repeated in ``configs/bbob.yaml``): the ``bbob`` suite of
coco-experiment, functions 1-24, dimensions 2, 5, 10, 20, instances 1-3; a budget of
``budget * d`` evaluations per problem; the same population for all algorithms,
$K = \lfloor 4 + 3\ln d\rfloor$ samples per iteration; the initial distribution
$\mathcal N(x_0, \sigma_0^2I)$ with COCO's ``initial_solution`` $x_0$ and $\sigma_0 = 2$; the
same KL bound eps for ProjectionPS, ProjectionPS-CSA, MORE and REPS (beta for ProjectionPS and
MORE; MORE's ridge 0.1) and ``cas_more_eps`` for CAS-MORE. One run is one (algorithm,
dimension): our algorithms search all problems of that dimension as one batch of independent
distributions; CMA-ES ([`CMAES`][experiments.tools.cma_es.CMAES])
runs them one after the other.

**COCO's logger.** Each run records every evaluated point and then replays them, problem by
problem, through a ``cocoex.Observer`` (COCO's logger observes one problem at a time), into
``<out>/tb/<run id>/coco`` (git-ignored: large). The report merges them per algorithm under
``<out>/coco/<algorithm>`` and, with ``cocopp: true``, runs cocopp on them (runtime ECDFs and the
rest of COCO's post-processing in ``<out>/ppdata``, git-ignored too).

**ECDF areas.** From the replayed logs (the optimum $f^*$ is read from the logger's headers)
each run stores, per problem, the first evaluation that reaches each of the 51 targets
$f^* + 10^{t}$, $t = 2, 1.8, \dots, -8$. The runtime ECDF of a dimension is the share of
(problem, target) pairs reached within $x$ evaluations; its area is taken over
$\log_{10}(x/d) \in [0, \log_{10}\text{budget}]$ and normalized to [0, 1] (1: every target at the
first evaluation; 0: none within the budget). The report writes ``bbob.png`` (the ECDFs, one panel
per d), ``bbob.md`` (areas per d and algorithm with 95% bootstrap intervals over problems, and the
area per function group) and ``bbob_summary.json``.

    python -m experiments configs/bbob.yaml            # full (hours on one core)
    python -m experiments configs/bbob_reduced.yaml    # minutes
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from experiments.runner import Run
from experiments.studies.plotting import save_figure, write_table, write_text
from experiments.studies.searchers import CAS_MORE_EPS, SEARCHERS, make_searcher

__all__ = ["ALGOS", "TARGETS", "Config", "ecdf_area", "report", "run", "runs"]

ALGOS: tuple[str, ...] = SEARCHERS
"""Every searcher of the study (see [`searchers`][experiments.studies.searchers])."""
DEFAULT_ALGOS: tuple[str, ...] = ("ProjectionPS", "MORE", "REPS", "CMA-ES")
TARGETS: np.ndarray = 10.0 ** np.linspace(2.0, -8.0, 51)
"""The 51 target precisions $f - f^*$ of the ECDFs."""
GROUPS: dict[str, range] = {
    "separable (f1-5)": range(1, 6),
    "moderate (f6-9)": range(6, 10),
    "ill-conditioned (f10-14)": range(10, 15),
    "multi-modal (f15-19)": range(15, 20),
    "weak structure (f20-24)": range(20, 25),
}


@dataclass
class Config:
    """Settings of the BBOB study.

    Attributes:
        algos: a subset of ``ALGOS``.
        dims: dimensions, each in {2, 3, 5, 10, 20, 40}.
        functions: BBOB function numbers in [1, 24].
        instances: instance numbers, >= 1.
        budget: evaluations per problem divided by d, >= 10.
        eps: the KL bound of ProjectionPS, ProjectionPS-CSA, MORE and REPS.
        cas_more_eps: the KL bound of CAS-MORE (see
            [`CAS_MORE_EPS`][experiments.studies.searchers.CAS_MORE_EPS]).
        beta: the entropy bound of ProjectionPS and MORE, in [0, eps).
        more_ridge: MORE's ridge penalty.
        sigma0: initial standard deviation, > 0.
        seed: the seed of every run.
        cocopp: run cocopp in the report (slow; needs the raw logs of every run).
    """

    algos: list[str] = field(default_factory=lambda: list(DEFAULT_ALGOS))
    dims: list[int] = field(default_factory=lambda: [2, 5, 10, 20])
    functions: list[int] = field(default_factory=lambda: list(range(1, 25)))
    instances: list[int] = field(default_factory=lambda: [1, 2, 3])
    budget: int = 1000
    eps: float = 0.1
    cas_more_eps: float = CAS_MORE_EPS
    beta: float = 0.05
    more_ridge: float = 0.1
    sigma0: float = 2.0
    seed: int = 0
    cocopp: bool = False

    def __post_init__(self) -> None:
        bad = [a for a in self.algos if a not in ALGOS]
        if not self.algos or bad:
            raise ValueError(f"algos must be a non-empty subset of {list(ALGOS)}, got {self.algos}")
        if not self.dims or any(d not in (2, 3, 5, 10, 20, 40) for d in self.dims):
            raise ValueError(f"dims must be in {{2, 3, 5, 10, 20, 40}}, got {self.dims}")
        if not self.functions or any(not 1 <= f <= 24 for f in self.functions):
            raise ValueError(f"functions must be in [1, 24], got {self.functions}")
        if not self.instances or any(i < 1 for i in self.instances):
            raise ValueError(f"instances must be >= 1, got {self.instances}")
        if self.budget < 10:
            raise ValueError(f"budget must be >= 10, got {self.budget}")
        if not self.eps > 0:
            raise ValueError(f"eps must be > 0, got {self.eps}")
        if not self.cas_more_eps > 0:
            raise ValueError(f"cas_more_eps must be > 0, got {self.cas_more_eps}")
        if not 0 <= self.beta < self.eps:
            raise ValueError(f"beta must be in [0, eps), got {self.beta}")
        if not self.more_ridge > 0:
            raise ValueError(f"more_ridge must be > 0, got {self.more_ridge}")
        if not self.sigma0 > 0:
            raise ValueError(f"sigma0 must be > 0, got {self.sigma0}")


def population(d: int) -> int:
    """``K = floor(4 + 3 ln d)``, every algorithm's samples per iteration."""
    return int(4 + 3 * math.log(d))


def runs(cfg: Config) -> list[Run]:
    """One run per (algorithm, dimension)."""
    return [Run.make(cfg.seed, algo=a, dim=d) for d in cfg.dims for a in cfg.algos]


def _problems(cfg: Config, d: int) -> tuple[Any, list[Any]]:
    """The suite and its problems of dimension d (each from ``get_problem``, so that all stay
    valid at once; iterating a suite frees each problem when it moves on)."""
    import cocoex

    fns = ",".join(str(f) for f in cfg.functions)
    inst = ",".join(str(i) for i in cfg.instances)
    suite = cocoex.Suite(
        "bbob", "", f"dimensions:{d} function_indices:{fns} instance_indices:{inst}"
    )
    return suite, [suite.get_problem(i) for i in range(len(suite))]


def _search(cfg: Config, algo: str, problems: list[Any], seed: int) -> list[np.ndarray]:
    """Runs the algorithm on every problem; returns each problem's evaluated points ``[n, d]``."""
    d = problems[0].dimension
    k = population(d)
    iterations = cfg.budget * d // k
    x0 = np.stack([np.asarray(p.initial_solution, dtype=float) for p in problems])
    settings = {
        "eps": cfg.eps,
        "cas_more_eps": cfg.cas_more_eps,
        "beta": cfg.beta,
        "more_ridge": cfg.more_ridge,
        "sigma0": cfg.sigma0,
        "population": k,
    }
    if algo == "CMA-ES":
        out = []
        for i, p in enumerate(problems):
            es = make_searcher(algo, torch.as_tensor(x0[i]), None, seed=seed + i, **settings)
            xs = []
            for _ in range(iterations):
                theta = es.ask()
                es.tell(theta, -np.array([p(x) for x in theta]))
                xs.append(theta)
            out.append(np.concatenate(xs))
        return out
    b = len(problems)
    mean = torch.as_tensor(x0, dtype=torch.float64)
    cov = (cfg.sigma0**2 * torch.eye(d, dtype=torch.float64)).expand(b, d, d).clone()
    searcher = make_searcher(algo, mean, cov, seed=seed, **settings)
    xs = []
    for _ in range(iterations):
        theta = searcher.ask(k)
        pts = theta.numpy()
        f = np.array([[p(x) for x in pts[i]] for i, p in enumerate(problems)])
        searcher.tell(theta, torch.as_tensor(-f))
        xs.append(pts)
    stacked = np.concatenate(xs, axis=1)  # [B, n, d]
    return list(stacked)


def _replay(problems: list[Any], points: list[np.ndarray], folder: Path, algo: str) -> None:
    """Evaluates each problem's points again under COCO's logger, writing into ``folder``."""
    import cocoex

    folder.parent.mkdir(parents=True, exist_ok=True)
    rel = os.path.relpath(folder, os.getcwd())
    # COCO writes under "exdata/<result_folder>" of the working directory
    observer = cocoex.Observer("bbob", f"result_folder: ../{rel} algorithm_name: {algo}")
    for p, xs in zip(problems, points, strict=True):
        p.observe_with(observer)
        for x in xs:
            p(x)
        p.free()
    exdata = Path("exdata")
    if exdata.is_dir() and not any(exdata.iterdir()):
        exdata.rmdir()


_FOPT = re.compile(r"Fopt \(([-+0-9.eE]+)\)")


def _optima(folder: Path) -> dict[tuple[int, int], list[float]]:
    """``{(function, dim): [f* of each replayed instance, in order]}`` from the logger's headers."""
    out: dict[tuple[int, int], list[float]] = {}
    for path in folder.rglob("*.tdat"):
        m = re.search(r"_f(\d+)_DIM(\d+)\.tdat$", path.name)
        if m is None:
            continue
        values = [float(v) for v in _FOPT.findall(path.read_text())]
        out[(int(m.group(1)), int(m.group(2)))] = values
    return out


def runtimes(values: np.ndarray, fopt: float) -> list[int | None]:
    """First evaluation (1-based) at which ``values - fopt`` reaches each of `TARGETS`."""
    best = np.minimum.accumulate(values) - fopt
    out: list[int | None] = []
    for t in TARGETS:
        hit = np.nonzero(best <= t)[0]
        out.append(int(hit[0]) + 1 if hit.size else None)
    return out


def run(cfg: Config, run: Run, writer: Any) -> dict[str, Any]:
    """One algorithm on every problem of one dimension.

    Returns:
        ``algo``, ``dim``, ``budget`` (evaluations per problem) and ``problems``: per problem
        ``function``, ``instance``, ``fopt``, ``final`` (best $f - f^*$) and ``runtimes`` (the
        first evaluation reaching each target of `TARGETS`, None if never).
    """
    algo, d = str(run.params["algo"]), int(run.params["dim"])
    suite, problems = _problems(cfg, d)
    points = _search(cfg, algo, problems, run.seed)
    tmp = None
    if writer is not None:
        folder = Path(writer.log_dir) / "coco"
    else:
        tmp = tempfile.mkdtemp()
        folder = Path(tmp) / "coco"
    if folder.exists():
        shutil.rmtree(folder)
    replay_suite, replay_problems = _problems(cfg, d)
    _replay(replay_problems, points, folder, algo)
    del replay_suite
    optima = _optima(folder)
    seen: dict[tuple[int, int], int] = {}
    records = []
    for p, xs in zip(problems, points, strict=True):
        key = (p.id_function, d)
        j = seen.get(key, 0)
        seen[key] = j + 1
        fopt = optima[key][j]
        values = np.array([p(x) for x in xs])
        records.append(
            {
                "function": p.id_function,
                "instance": p.id_instance,
                "fopt": fopt,
                "final": float(values.min() - fopt),
                "runtimes": runtimes(values, fopt),
            }
        )
        if writer is not None:
            writer.add_scalar(
                f"final_log10/f{p.id_function}",
                math.log10(max(values.min() - fopt, 1e-12)),
                p.id_instance,
            )
    for p in problems:
        p.free()
    del suite
    if tmp is not None:
        shutil.rmtree(tmp)
    return {"algo": algo, "dim": d, "budget": cfg.budget * d, "problems": records}


RESULT_KEYS: tuple[str, ...] = ("algo", "dim", "problems")
"""The keys of a result that the report reads (a record without one is rerun)."""


def _pairs(result: dict[str, Any]) -> np.ndarray:
    """log10(runtime / d) per (problem, target) ``[P, 51]``, inf where never reached."""
    d = result["dim"]
    rows = [
        [math.log10(r / d) if r is not None else math.inf for r in p["runtimes"]]
        for p in result["problems"]
    ]
    return np.asarray(rows, dtype=float)


def ecdf_area(log_rt: np.ndarray, budget: float) -> float:
    r"""Normalized area under the runtime ECDF over $\log_{10}(x/d) \in [0, \log_{10}B]$.

    Args:
        log_rt: $\log_{10}$(runtime / d) per (problem, target), inf where never reached.
        budget: B, the evaluations per problem divided by d (> 1).

    Returns:
        The mean over pairs of $\max(0, 1 - \max(\text{log\_rt}, 0)/\log_{10}B)$.
    """
    top = math.log10(budget)
    clipped = np.clip(log_rt, 0.0, None)
    return float(np.mean(np.clip(1.0 - clipped / top, 0.0, 1.0)))


def _area_interval(log_rt: np.ndarray, budget: float) -> tuple[float, float]:
    """95% bootstrap interval of the ECDF area over problems: the area is the mean of the
    per-problem areas (every problem has the same 51 targets), resampled by
    [`mean_interval()`][experiments.studies.statistics.mean_interval]."""
    from experiments.studies.statistics import mean_interval

    per_problem = [ecdf_area(row[None], budget) for row in log_rt]
    _, low, high = mean_interval(per_problem)
    return low, high


def _group_areas(result: dict[str, Any], log_rt: np.ndarray, budget: float) -> dict[str, float]:
    """ECDF area per function group of `GROUPS` that has problems in ``result``."""
    groups = {}
    for g, fs in GROUPS.items():
        mask = np.array([p["function"] in fs for p in result["problems"]])
        if mask.any():
            groups[g] = ecdf_area(log_rt[mask], budget)
    return groups


def _figure(cfg: Config, by: dict, dims: list[int], algos: list[str], path: Path) -> None:
    """``bbob.png``: the runtime ECDF of each algorithm, one panel per dimension."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(3.6 * len(dims), 3.4), layout="constrained")
    axes = fig.subplots(1, len(dims), squeeze=False)[0]
    grid = np.linspace(0.0, math.log10(cfg.budget), 200)
    for ax, d in zip(axes, dims, strict=True):
        for i, algo in enumerate(algos):
            if (algo, d) in by:
                lr = _pairs(by[(algo, d)])
                ax.plot(grid, [(lr <= x).mean() for x in grid], color=f"C{i}", label=algo)
        ax.set_title(f"d = {d}, {len(cfg.functions)} functions x {len(cfg.instances)} instances")
        ax.set_xlabel("log10(evaluations / d)")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("share of (problem, target) pairs")
    axes[0].legend(fontsize="small", loc="upper left")
    save_figure(fig, path)


def _areas(
    cfg: Config, by: dict, dims: list[int], algos: list[str]
) -> tuple[list[list[Any]], dict[str, Any]]:
    """The table rows (area with its interval, area per group) and the summary JSON."""
    summary: dict[str, Any] = {"ecdf_area": {}, "groups": {}}
    rows = []
    for d in dims:
        for algo in [a for a in algos if (a, d) in by]:
            lr = _pairs(by[(algo, d)])
            area = ecdf_area(lr, cfg.budget)
            lo, hi = _area_interval(lr, cfg.budget)
            groups = _group_areas(by[(algo, d)], lr, cfg.budget)
            summary["ecdf_area"][f"{algo},d={d}"] = {"area": area, "ci95": [lo, hi]}
            summary["groups"][f"{algo},d={d}"] = groups
            cells = [f"{groups[g]:.3f}" if g in groups else "-" for g in GROUPS]
            rows.append([d, algo, f"{area:.3f} [{lo:.3f}, {hi:.3f}]", *cells])
    return rows, summary


def _merge_coco(cfg: Config, results: dict[str, dict], algos: list[str], outdir: Path) -> None:
    """Copies each run's COCO logs under ``<outdir>/coco/<algorithm>/d<dim>``; with
    ``cfg.cocopp``, runs cocopp on them into ``<outdir>/ppdata``."""
    merged = outdir / "coco"
    for algo in algos:
        dest = merged / algo
        if dest.exists():
            shutil.rmtree(dest)
        for rid, r in results.items():
            src = outdir / "tb" / rid / "coco"
            if r["algo"] == algo and src.is_dir():
                shutil.copytree(src, dest / f"d{r['dim']}")
    if cfg.cocopp and merged.is_dir():
        import cocopp

        folders = [str(merged / a) for a in algos if (merged / a).is_dir()]
        cocopp.main(["-o", str(outdir / "ppdata"), *folders])


def report(cfg: Config, results: dict[str, dict], outdir: Path) -> None:
    """Writes ``bbob.png``, ``bbob.md`` and ``bbob_summary.json``; with ``cfg.cocopp``, cocopp's
    output in ``ppdata``.

    Args:
        cfg: the config.
        results: run id -> result of `run()`.
        outdir: where to write.
    """
    if not results:
        return
    by = {(r["algo"], r["dim"]): r for r in results.values()}
    dims = [d for d in cfg.dims if any(k[1] == d for k in by)]
    algos = [a for a in cfg.algos if any(k[0] == a for k in by)]
    _figure(cfg, by, dims, algos, outdir / "bbob.png")
    rows, summary = _areas(cfg, by, dims, algos)
    title = (
        f"BBOB: runtime ECDF area (51 targets 1e2..1e-8, budget {cfg.budget} d, "
        f"eps = {cfg.eps}, K = 4 + 3 ln d)"
    )
    headers = ["d", "algorithm", "ECDF area [95% CI]", *GROUPS]
    text = write_table(outdir / "bbob.md", headers, rows, title=title)
    write_text(outdir / "bbob_summary.json", json.dumps(summary, indent=2))
    print(text)
    _merge_coco(cfg, results, algos, outdir)
