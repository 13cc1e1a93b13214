r"""Benchmark: ProjectionPS, REPS and MORE side by side with CMA-ES (the ``cma`` package).

The Fig. 1 setting (the 11 functions of :func:`rl.envs.toy_functions.fig1_functions`, initial
distribution ``N(0, I)``, eps = 0.1, 100 iterations) for each sample count K. CMA-ES
(``cma.CMAEvolutionStrategy``, population size K, initial mean 0 and step size 1, so the same
initial distribution) runs one function at a time; it has no KL bound, and its KL between
successive search distributions :math:`\mathcal N(m, \sigma^2C)` is measured all the same. Our
three run all 11 functions as one batch; their time per update is the batched time divided by
the number of functions (also printed undivided).

Hyper-parameters: ProjectionPS beta = 0.05 with its defaults (Adam, lr 0.01, 100 steps), MORE
beta = 0.05 and ridge 1e-3, REPS maximum-likelihood fit, CMA-ES ``cma``'s defaults; none tuned
for this benchmark (the Fig. 1 sweep found beta = 0.09 and, at small K, ridge 0.1 better).

Printed per K and method: the final normalized return (exact expected return of the last
distribution, mapped to [0, 1] per function with the min/max over all methods of this benchmark
and iterations), the largest KL between successive distributions, and the time per update.

    python -m experiments.bench_peers [--iterations 100] [--ks 27 9 6 3]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable

import numpy as np
import torch

from rl.envs.toy_functions import ToyFunctions, fig1_functions, fig1_initial_distribution
from rl.search import MORE, REPS, ProjectionPS
from rl.search.gaussian import kl


def _run_ours(
    make: Callable[[torch.Tensor, torch.Tensor], object], fns: ToyFunctions, k: int, iters: int
) -> tuple[np.ndarray, float, float]:
    b = fns.batch_size
    mean0, cov0 = fig1_initial_distribution()
    algo = make(mean0.expand(b, 2).clone(), cov0.expand(b, 2, 2).clone())
    returns = [fns.expected_value(algo.mean, algo.cov)]
    max_kl = 0.0
    start = time.perf_counter()
    for _ in range(iters):
        theta = algo.ask(k)
        info = algo.tell(theta, fns(theta))
        returns.append(fns.expected_value(algo.mean, algo.cov))
        max_kl = max(max_kl, float(info["kl"].max()))
    seconds = (time.perf_counter() - start) / iters
    return torch.stack(returns).numpy(), max_kl, seconds


def _cma_dist(es: object) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and covariance :math:`\\sigma^2 C` of a CMA-ES search distribution."""
    cov = es.sigma**2 * np.asarray(es.sm.C, dtype=float)
    return torch.tensor(es.mean, dtype=torch.float64), torch.tensor(cov)


def _one_value(fns: ToyFunctions, i: int, mean: torch.Tensor, cov: torch.Tensor) -> float:
    """Exact expected value of function i under N(mean, cov)."""
    b = fns.batch_size
    means = torch.zeros(b, 2, dtype=torch.float64)
    covs = torch.eye(2, dtype=torch.float64).expand(b, 2, 2).clone()
    means[i], covs[i] = mean, cov
    return float(fns.expected_value(means, covs)[i])


def _run_cma(fns: ToyFunctions, k: int, iters: int, seed: int) -> tuple[np.ndarray, float, float]:
    import cma

    b = fns.batch_size
    out = np.zeros((iters + 1, b))
    max_kl, total = 0.0, 0.0
    for i in range(b):
        es = cma.CMAEvolutionStrategy(
            np.zeros(2), 1.0, {"popsize": k, "seed": seed + 1 + i, "verbose": -9, "tolx": 0}
        )
        m, c = _cma_dist(es)
        out[0, i] = _one_value(fns, i, m, c)
        for t in range(iters):
            start = time.perf_counter()
            xs = es.ask()
            theta = torch.zeros(b, k, 2, dtype=torch.float64)
            theta[i] = torch.tensor(np.asarray(xs), dtype=torch.float64)
            f = fns(theta)[i].numpy()
            es.tell(xs, (-f).tolist())  # cma minimizes
            total += time.perf_counter() - start
            m2, c2 = _cma_dist(es)
            lt, lt_old = torch.linalg.cholesky(c2), torch.linalg.cholesky(c)
            max_kl = max(max_kl, float(kl(m2[None], lt[None], m[None], lt_old[None])[0]))
            m, c = m2, c2
            out[t + 1, i] = _one_value(fns, i, m, c)
    return out, max_kl, total / (iters * b)


def main(argv: list[str] | None = None) -> None:
    """Runs the benchmark and prints one table per K."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--ks", type=int, nargs="+", default=[27, 9, 6, 3])
    parser.add_argument("--eps", type=float, default=0.1)
    parser.add_argument("--beta", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    fns = fig1_functions()
    b = fns.batch_size
    print(
        f"machine: {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} cores, "
        f"torch {torch.__version__} ({torch.get_num_threads()} thread), "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    methods: dict[str, Callable[[torch.Tensor, torch.Tensor], object]] = {
        "ProjectionPS": lambda m, c: ProjectionPS(
            m, c, eps=args.eps, beta=args.beta, seed=args.seed
        ),
        "REPS": lambda m, c: REPS(m, c, eps=args.eps, seed=args.seed),
        "MORE": lambda m, c: MORE(m, c, eps=args.eps, beta=args.beta, ridge=1e-3, seed=args.seed),
    }
    for k in args.ks:
        curves, kls, secs, batched = {}, {}, {}, {}
        for name, make in methods.items():
            curves[name], kls[name], batched[name] = _run_ours(make, fns, k, args.iterations)
            secs[name] = batched[name] / b
        curves["CMA-ES"], kls["CMA-ES"], secs["CMA-ES"] = _run_cma(
            fns, k, args.iterations, args.seed
        )
        stacked = np.concatenate(list(curves.values()))
        lo, hi = stacked.min(0), stacked.max(0)
        span = np.where(hi > lo, hi - lo, 1.0)
        ref = secs["CMA-ES"]
        print(f"\nK = {k}, {args.iterations} iterations, {b} functions, eps = {args.eps}")
        print(
            f"{'method':<13} {'final norm. return':>19} {'max KL':>9} "
            f"{'ms/update/fn':>13} {'x CMA-ES':>9} {'ms/update (batch)':>18}"
        )
        for name, c in curves.items():
            final = (c[-1] - lo) / span
            per_batch = f"{1e3 * batched[name]:.2f}" if name in batched else "-"
            print(
                f"{name:<13} {final.mean():>11.3f} ± {final.std():.3f} {kls[name]:>9.3g} "
                f"{1e3 * secs[name]:>13.3f} {secs[name] / ref:>9.2f} {per_batch:>18}"
            )


if __name__ == "__main__":
    main()
