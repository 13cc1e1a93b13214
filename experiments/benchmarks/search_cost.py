r"""Benchmark: the cost of a search update against d, ProjectionPS beside MORE and CMA-ES.

On the d-dimensional ill-conditioned quadratic

$$
f(\theta) = -\sum_{i=1}^d c^{(i-1)/(d-1)}\,\theta_i^2 \qquad (c = 100,\ \text{optimum } 0),
$$

from $\mathcal N(\mathbf 1, I)$, with eps = 0.1, beta = 0.05 and $K = \lfloor 4 + 3\ln d\rfloor$
samples per iteration (CMA-ES's default population), each method runs one search of
``--iterations`` updates, one torch thread:

* ``ProjectionPS`` (its defaults: Adam, lr 0.01, 100 steps, autograd through the projection),
* ``MORE`` (ridge 0.1, the Fig. 1 choice at small K),
* ``CMA-ES`` ([`CMAES`][experiments.tools.cma_es.CMAES], population K, step size 1).

Per d and method it prints the time per update (ask, evaluate, tell; median over the updates of a
run), its ratio to MORE's, and f at the final mean. Beside them, the column ``one L∘g eval`` is
the time of one forward and backward pass of ProjectionPS's inner objective $L\circ g$ (Eq. 4
through [`GaussianEntropyKLProjection`][projection_layers.GaussianEntropyKLProjection], autograd),
the unit of work of any iterative inner solver, at a point where the KL bound is active (median
of ``--eval-repeats`` passes), with its ratio to MORE's whole update: an inner solver that needs
more evaluations than the inverse of that ratio cannot be as cheap as MORE. The methods run
interleaved, ``--repeats`` times, and every repeat prints its own ratios, so the spread on a
shared machine shows. Run:

    python -m experiments.benchmarks.search_cost [--dims 2 5 10 20 50 100] [--repeats 3] \
        [--out results/search_cost] [--projection-ps start=gradient steps=25]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from experiments.extras import require
from experiments.tools.cma_es import CMAES
from projection_layers import GaussianEntropyKLProjection
from projection_layers.functional import gaussian_log_prob
from rl.search import MORE, ProjectionPS
from rl.search.base import standardize
from rl.search.samples import importance_sampled_objective

METHODS: tuple[str, ...] = ("ProjectionPS", "MORE", "CMA-ES")
EVAL = "one L∘g eval"
"""The column of one forward and backward pass of ProjectionPS's inner objective."""


def quadratic(d: int, cond: float = 100.0) -> Callable[[torch.Tensor], torch.Tensor]:
    """The benchmark's ``f(theta [..., d]) -> [...]`` (maximum 0 at theta = 0)."""
    c = cond ** (torch.arange(d, dtype=torch.float64) / max(d - 1, 1))
    return lambda theta: -(c * theta.square()).sum(-1)


def sample_count(d: int) -> int:
    """``K = floor(4 + 3 ln d)``."""
    return int(4 + 3 * math.log(d))


def one_run(
    method: str, d: int, iterations: int, seed: int, pps_kwargs: dict[str, Any] | None = None
) -> tuple[float, float]:
    """One search; returns ``(median seconds per update, f at the final mean)``.
    ``pps_kwargs``: extra keyword arguments of ProjectionPS (``--projection-ps``)."""
    f = quadratic(d)
    k = sample_count(d)
    mean0, cov0 = torch.ones(d, dtype=torch.float64), torch.eye(d, dtype=torch.float64)
    if method == "CMA-ES":
        algo = CMAES(mean0.numpy(), 1.0, k, seed)
    elif method == "MORE":
        algo = MORE(mean0, cov0, eps=0.1, beta=0.05, ridge=0.1, seed=seed)
    else:
        algo = ProjectionPS(mean0, cov0, eps=0.1, beta=0.05, seed=seed, **(pps_kwargs or {}))
    times = []
    for _ in range(iterations):
        start = time.perf_counter()
        if isinstance(algo, CMAES):
            theta = algo.ask()
            algo.tell(theta, f(torch.as_tensor(theta)).numpy())
        else:
            theta = algo.ask(k)
            algo.tell(theta, f(theta))
        times.append(time.perf_counter() - start)
    return statistics.median(times), float(f(algo.mean))


def one_evaluation(d: int, repeats: int, seed: int) -> float:
    r"""Median seconds of one forward and backward pass of ProjectionPS's inner objective.

    The objective is the one ProjectionPS maximizes in an update, in q's whitened coordinates
    ($q = \mathcal N(0, I)$): Eq. (4) with K standardized returns of the benchmark's quadratic,
    $\pi = g(\text{params})$ with g = ``GaussianEntropyKLProjection(0.1, 0.05)``, evaluated at
    $g^{-1}(q)$ with the mean parameter moved by 0.5 in every coordinate (KL bound active).
    """
    k = sample_count(d)
    proj = GaussianEntropyKLProjection(0.1, 0.05)
    gen = torch.Generator().manual_seed(seed)
    z = torch.randn(1, k, d, generator=gen, dtype=torch.float64)
    y = standardize(quadratic(d)(z + 1.0))[0]
    zero = torch.zeros(1, d, dtype=torch.float64)
    eye = torch.eye(d, dtype=torch.float64).expand(1, d, d).contiguous()
    log_q = gaussian_log_prob(z, zero, eye)
    mean_p, tril_p = proj.inverse(zero, eye)
    mean_p = (mean_p.detach() + 0.5).requires_grad_(True)
    tril_p = tril_p.detach().clone().requires_grad_(True)
    times = []
    for _ in range(repeats + 1):  # the first pass warms up
        start = time.perf_counter()
        m, lt = proj(mean_p, tril_p, zero, eye)
        value = importance_sampled_objective(gaussian_log_prob(z, m, lt), log_q, y)
        (-value.sum()).backward()
        times.append(time.perf_counter() - start)
        mean_p.grad = tril_p.grad = None
    return statistics.median(times[1:])


def _fmt(ms: float) -> str:
    """Milliseconds with 3 significant digits, without an exponent."""
    return f"{ms:.0f}" if ms >= 100 else f"{ms:.3g}"


def main(argv: list[str] | None = None) -> None:
    """Prints one table per repeat and a summary with the spread over repeats (also written to
    ``--out`` as ``search_cost.md`` and ``search_cost.json`` if given)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dims", type=int, nargs="+", default=[2, 5, 10, 20, 50, 100])
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--eval-repeats", type=int, default=50, help="passes per one-eval timing")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--skip-projection-ps-above", type=int, default=100, help="skip ProjectionPS for larger d"
    )
    parser.add_argument("--out", type=Path, default=None, help="folder for the summary table")
    parser.add_argument(
        "--projection-ps",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="ProjectionPS keyword arguments, e.g. start=gradient steps=25 (ints and floats "
        "parsed as numbers)",
    )
    args = parser.parse_args(argv)
    pps_kwargs: dict[str, Any] = {}
    for item in args.projection_ps:
        key, _, value = item.partition("=")
        for kind in (int, float, str):
            try:
                pps_kwargs[key] = kind(value)
                break
            except ValueError:
                continue
    try:
        require("cma", "the search-cost benchmark (its CMA-ES column)")
    except ModuleNotFoundError as e:
        parser.exit(2, f"error: {e}\n")
    torch.set_num_threads(1)
    machine = (
        f"{platform.machine()} {platform.processor() or ''}, {os.cpu_count()} cores, "
        f"torch {torch.__version__} ({torch.get_num_threads()} thread), "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    print(f"machine: {machine}")
    if pps_kwargs:
        print(f"ProjectionPS options: {pps_kwargs}")
    ms: dict[tuple[int, str], list[float]] = {}
    final: dict[tuple[int, str], float] = {}
    for rep in range(args.repeats):
        print(f"\nrepeat {rep}: ms per update (x MORE), f at the final mean, {args.iterations} its")
        for d in args.dims:
            cells = []
            for method in METHODS:
                if method == "ProjectionPS" and d > args.skip_projection_ps_above:
                    cells.append(f"{method}: skipped")
                    continue
                sec, fin = one_run(method, d, args.iterations, args.seed, pps_kwargs)
                ms.setdefault((d, method), []).append(1e3 * sec)
                final[(d, method)] = fin
            ms.setdefault((d, EVAL), []).append(1e3 * one_evaluation(d, args.eval_repeats, rep))
            ref = ms[(d, "MORE")][-1]
            for method in (*METHODS, EVAL):
                if (d, method) in ms and len(ms[(d, method)]) == rep + 1:
                    t = ms[(d, method)][-1]
                    fin = f" f={final[(d, method)]:.3g}" if method != EVAL else ""
                    cells.append(f"{method} {t:.3f} ms (x{t / ref:.3f}){fin}")
            print(f"d={d:>3} K={sample_count(d):>2}: " + " | ".join(cells))
    title = (
        f"ms per update, median over {args.repeats} repeats [min, max], ratio to MORE's (median), "
        f"f at the final mean after {args.iterations} updates; {EVAL}: one forward and backward "
        f"pass of ProjectionPS's inner objective"
    )
    header = "| d | K | " + " | ".join((*METHODS, EVAL)) + " |"
    lines = [header, "|" + "---|" * (len(METHODS) + 3)]
    summary: dict[str, dict[str, dict[str, float]]] = {}
    for d in args.dims:
        ref = float(np.median(ms[(d, "MORE")]))
        cells = []
        for method in (*METHODS, EVAL):
            if (d, method) not in ms:
                cells.append("-")
                continue
            v = ms[(d, method)]
            med = float(np.median(v))
            cell = f"{_fmt(med)} [{_fmt(min(v))}, {_fmt(max(v))}] x{med / ref:.3g}"
            entry = {"ms": med, "min": min(v), "max": max(v), "x_more": med / ref}
            if method != EVAL:
                cell += f", f={final[(d, method)]:.3g}"
                entry["final_f"] = final[(d, method)]
            cells.append(cell)
            summary.setdefault(str(d), {})[method] = entry
        lines.append(f"| {d} | {sample_count(d)} | " + " | ".join(cells) + " |")
    text = "\n".join(lines)
    print(f"\nsummary: {title}\n{text}")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        command = "python -m experiments.benchmarks.search_cost " + " ".join(argv or sys.argv[1:])
        (args.out / "search_cost.md").write_text(
            f"# Search cost against d\n\n`{command.strip()}`\n\nmachine: {machine}\n\n"
            f"{title}.\n\n{text}\n",
            encoding="utf-8",
        )
        record = {"command": command.strip(), "machine": machine, "summary": summary}
        (args.out / "search_cost.json").write_text(json.dumps(record, indent=2), encoding="utf-8")


if __name__ == "__main__":
    main()
