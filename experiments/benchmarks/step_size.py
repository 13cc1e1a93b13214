r"""Benchmark: does step-size adaptation (``step_size="csa"``) help the KL-bounded searches?

Three families of generated functions (minimised; ``f >= 0``, optimum ``x*``), each with a random
rotation Q and optimum drawn from the seed (not BBOB instances):

* ``sphere_far``: $f = \|x - x^*\|^2$, started $31.6$ away ($\|x_0 - x^*\| = 10^{1.5}$);
* ``ellipsoid_far``: $f = \sum_i 10^{4(i-1)/(d-1)}(Q(x - x^*))_i^2$, started $31.6$ away;
* ``illcond_near``: $f = \sum_i 10^{2(i-1)/(d-1)}(Q(x - x^*))_i^2$, started $1$ away;

all from $\mathcal N(x_0, I)$, K samples per update. Each method runs the seeds as one batch and
prints $\log_{10}$ of f at the final mean, per seed and averaged, and the largest KL between
successive distributions (every bounded method must stay at or below eps). Run:

    python -m experiments.benchmarks.step_size [--d 10] [--k 10] [--updates 80] \
        [--seeds 1000 1001] [--methods ...]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from rl.search import MORE, ProjectionPS

FAMILIES = ("sphere_far", "ellipsoid_far", "illcond_near")
METHODS = ("ProjectionPS", "ProjectionPS-CSA", "MORE", "CAS-MORE", "CMA-ES")


def make_function(family: str, d: int, seed: int) -> tuple[torch.Tensor, object]:
    """``(x0 [d], f)`` for one family and seed; ``f(x [..., d]) -> [...]`` (minimised)."""
    gen = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(d, d, generator=gen, dtype=torch.float64))
    x_star = torch.randn(d, generator=gen, dtype=torch.float64)
    direction = torch.randn(d, generator=gen, dtype=torch.float64)
    direction = direction / direction.norm()
    cond, dist = {"sphere_far": (1.0, 10**1.5), "ellipsoid_far": (1e4, 10**1.5)}.get(
        family, (1e2, 1.0)
    )
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    c = cond ** (torch.arange(d, dtype=torch.float64) / max(d - 1, 1))

    def f(x: torch.Tensor) -> torch.Tensor:
        y = (x - x_star) @ q.T
        return (c * y.square()).sum(-1)

    return x_star + dist * direction, f


def run(
    method: str,
    family: str,
    d: int,
    k: int,
    updates: int,
    seeds: list[int],
    eps: float,
    csa: dict | None = None,
    pps: dict | None = None,
) -> tuple[list[float], float]:
    """``csa``: keyword arguments of the CSA methods; ``pps``: of both ProjectionPS methods.

    Returns ``(log10 f at the final means [seeds], max KL over updates)``."""
    made = [make_function(family, d, s) for s in seeds]
    x0 = torch.stack([m[0] for m in made])
    cov = torch.eye(d, dtype=torch.float64).expand(len(seeds), d, d)
    if method == "CMA-ES":
        from experiments.tools.cma_es import CMAES

        out = []
        for (x, f), s in zip(made, seeds, strict=True):
            es = CMAES(x.numpy(), 1.0, k, s)
            for _ in range(updates):
                th = es.ask()
                es.tell(th, (-f(torch.as_tensor(th))).numpy())
            out.append(math.log10(float(f(es.mean))))
        return out, math.nan
    kw = {"eps": eps, "seed": seeds[0]}
    if method.startswith("ProjectionPS"):
        cls = ProjectionPS
        kw.update(pps or {})
    else:
        cls, kw["ridge"] = MORE, 0.1
    if method.endswith("CSA") or method == "CAS-MORE":
        kw["step_size"] = "csa"
        kw.update(csa or {})
    algo = cls(x0, cov, **kw)
    worst = 0.0
    for _ in range(updates):
        th = algo.ask(k)
        ret = -torch.stack([f(th[i]) for i, (_, f) in enumerate(made)])
        info = algo.tell(th, ret)
        worst = max(worst, float(info["kl"].max()))
    final = torch.stack([f(algo.mean[i]) for i, (_, f) in enumerate(made)])
    return torch.log10(final.clamp_min(1e-300)).tolist(), worst


def _options(items: list[str]) -> dict[str, int | float | str]:
    """``KEY=VALUE`` items as keyword arguments (ints, then floats, else strings)."""
    out: dict[str, int | float | str] = {}
    for item in items:
        key, _, value = item.partition("=")
        for kind in (int, float, str):
            try:
                out[key] = kind(value)
                break
            except ValueError:
                continue
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--d", type=int, default=10)
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--updates", type=int, default=80)
    parser.add_argument("--eps", type=float, default=0.1)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001])
    parser.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument(
        "--csa",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="keyword arguments of the CSA methods, e.g. csa_gain=2 csa_normalize=direction",
    )
    parser.add_argument(
        "--projection-ps",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="keyword arguments of both ProjectionPS methods, e.g. start=gradient steps=25",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    csa, pps = _options(args.csa), _options(args.projection_ps)
    print(
        f"d={args.d} K={args.k} updates={args.updates} eps={args.eps} seeds={args.seeds} "
        f"csa={csa} projection_ps={pps}: "
        "log10 f at the final mean (mean over seeds [per seed]), max KL"
    )
    print("| method | " + " | ".join(args.families) + " |")
    print("|---" * (len(args.families) + 1) + "|")
    for method in args.methods:
        cells = []
        for fam in args.families:
            start = time.perf_counter()
            vals, worst = run(
                method, fam, args.d, args.k, args.updates, args.seeds, args.eps, csa, pps
            )
            sec = time.perf_counter() - start
            per = ", ".join(f"{v:+.2f}" for v in vals)
            kl = "" if math.isnan(worst) else f" kl<={worst:.4g}"
            cells.append(f"{np.mean(vals):+.2f} [{per}]{kl} ({sec:.0f}s)")
        print(f"| {method} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
