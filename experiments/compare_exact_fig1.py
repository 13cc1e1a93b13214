"""ProjectionPS with the closed-form vs the exact-boundary KL projection on the Fig. 1 functions.

Runs :class:`rl.search.ProjectionPS` twice per sample count K on the 11 functions of Fig. 1
(:func:`rl.envs.toy_functions.fig1_functions`, initial distribution N(0, I), eps = 0.1), once
with the projection of Sec. 3 (``exact=False``) and once with ``exact=True``, with the same seed
(the same samples until the two runs diverge), and prints side by side, per K:

* the final normalized return, mean +/- std over the 11 functions (per function mapped to [0, 1]
  with the minimum and maximum reached by either variant, any K, any iteration, so the scale is
  not the one of ``fig1.md``, which normalizes over all algorithms);
* the KL between successive search distributions: its median over all updates, and the share of
  updates with KL >= 0.999 eps (on the boundary);
* the seconds per update (B = 11 functions at once).

The exact variant is ``ProjectionPS(..., exact=True)``, i.e.
``GaussianEntropyKLProjection(eps, beta, exact=True)``.

    python -m experiments.compare_exact_fig1                  # K = 27 9 6 3 (a few minutes)
    python -m experiments.compare_exact_fig1 --ks 9 3 --iterations 30
"""

from __future__ import annotations

import argparse
import platform
import time

import torch

from rl.envs.toy_functions import fig1_functions, fig1_initial_distribution
from rl.search import ProjectionPS


def run_variant(
    k: int, exact: bool, beta: float, lr: float, steps: int, iterations: int, seed: int, eps: float
) -> dict[str, torch.Tensor | float]:
    """One ProjectionPS run on the 11 functions.

    Returns:
        ``returns`` ``[iterations + 1, 11]`` (exact expected returns), ``kl`` ``[iterations, 11]``
        and ``seconds`` per update.
    """
    fns = fig1_functions()
    b = fns.batch_size
    mean0, cov0 = fig1_initial_distribution()
    algo = ProjectionPS(
        mean0.expand(b, 2).clone(),
        cov0.expand(b, 2, 2).clone(),
        eps=eps,
        beta=beta,
        lr=lr,
        steps=steps,
        seed=seed,
        exact=exact,
    )
    returns = [fns.expected_value(algo.mean, algo.cov)]
    kls = []
    start = time.perf_counter()
    for _ in range(iterations):
        theta = algo.ask(k)
        info = algo.tell(theta, fns(theta))
        returns.append(fns.expected_value(algo.mean, algo.cov))
        kls.append(info["kl"])
    seconds = (time.perf_counter() - start) / iterations
    return {"returns": torch.stack(returns), "kl": torch.stack(kls), "seconds": seconds}


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ks", type=int, nargs="+", default=[27, 9, 6, 3])
    parser.add_argument("--beta", type=float, default=0.09)
    parser.add_argument("--lr", type=float, default=0.01)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--eps", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = {}
    for k in args.ks:
        for exact in (False, True):
            out[(k, exact)] = run_variant(
                k, exact, args.beta, args.lr, args.steps, args.iterations, args.seed, args.eps
            )
    stacked = torch.cat([r["returns"] for r in out.values()])
    lo, hi = stacked.min(0).values, stacked.max(0).values
    span = torch.where(hi > lo, hi - lo, torch.ones_like(hi))
    print(
        f"# ProjectionPS on the 11 Fig. 1 functions: eps={args.eps}, beta={args.beta}, "
        f"lr={args.lr}, {args.steps} steps/update, {args.iterations} iterations, seed {args.seed}; "
        f"{platform.processor() or platform.machine()}, torch {torch.__version__}, 1 thread"
    )
    print(
        f"{'K':>3} | {'final normalized return':^33} | {'median KL':^19} | "
        f"{'share KL >= 0.999 eps':^23} | {'s / update':^17}"
    )
    print(
        f"{'':>3} | {'closed':^16}{'exact':^17} | {'closed':^9}{'exact':^10} | "
        f"{'closed':^11}{'exact':^12} | {'closed':^8}{'exact':^9}"
    )
    rows = []
    for k in args.ks:
        cells = {}
        for exact in (False, True):
            r = out[(k, exact)]
            final = (r["returns"][-1] - lo) / span
            kl = r["kl"]
            cells[exact] = {
                "final": f"{final.mean():.3f} ± {final.std(unbiased=False):.3f}",
                "median_kl": f"{kl.median():.4f}",
                "share": f"{(kl >= 0.999 * args.eps).double().mean():.3f}",
                "seconds": f"{r['seconds']:.3f}",
            }
        c, e = cells[False], cells[True]
        print(
            f"{k:>3} | {c['final']:^16}{e['final']:^17} | {c['median_kl']:^9}{e['median_kl']:^10} "
            f"| {c['share']:^11}{e['share']:^12} | {c['seconds']:^8}{e['seconds']:^9}",
            flush=True,
        )
        rows.append({"K": k, "closed": c, "exact": e})
    return rows


if __name__ == "__main__":
    main()
