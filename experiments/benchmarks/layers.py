"""Forward+backward cost of each projection layer, as ratios measured side by side.

For every layer, batch size and dimension this times one forward and backward pass of

* ``proj``: the projected parameterisation (the layer),
* ``plain``: the same computation without projection (the plain Gaussian / soft-max
  parameterisation: ``std = exp(lam)``, ``A = tril(P, -1) + diag(exp(diag P))``, ``log_softmax``),
* ``copy``: copying the input tensors once (the memory-traffic floor),

with the same downstream loss (a fixed random linear functional of the outputs), interleaved and
repeated, and prints the ratios ``proj/plain`` and ``proj/copy`` of the per-round minima. In the
``... exact`` rows ``proj`` is the ``exact=True`` variant and ``plain`` the closed form, so
``proj/plain`` is the cost of exact over closed form. With ``--compile`` each layer is also timed
under ``torch.compile(fullgraph=True)`` (inductor; a C++ compiler is needed for it), and the
``eager/compiled`` column is the speed-up that fusion gives. Run:

    python -m experiments.benchmarks.layers            # full table (a few minutes on 2 cores)
    python -m experiments.benchmarks.layers --quick    # batch 1e2 and 1e4 only
    python -m experiments.benchmarks.layers --quick --compile

Full covariances are skipped where batch * d * d exceeds ``--max-full-elements`` (memory).
"""

from __future__ import annotations

import argparse
import math
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch

from projection_layers import functional as PF

Tensors = tuple[torch.Tensor, ...]


@dataclass(frozen=True)
class Case:
    """One layer to benchmark: builds inputs, and the projected and plain forward maps."""

    name: str
    full: bool
    make: Callable[[int, int, torch.Generator], Tensors]
    proj: Callable[..., Tensors]
    plain: Callable[..., Tensors]


def _gauss_inputs(full: bool, with_q: bool):
    def make(batch: int, d: int, gen: torch.Generator) -> Tensors:
        mean = torch.randn(batch, d, generator=gen)
        param = (
            torch.randn(batch, d, d, generator=gen)
            if full
            else torch.randn(batch, d, generator=gen)
        )
        if not with_q:
            return (param,)
        q_mean = torch.randn(batch, d, generator=gen) * 0.1
        if full:
            q_cov = torch.eye(d).expand(batch, d, d).contiguous()
        else:
            q_cov = torch.ones(batch, d)
        return mean * 0.5, param * 0.5, q_mean, q_cov

    return make


def _plain_tril(param: torch.Tensor) -> torch.Tensor:
    return torch.tril(param, -1) + torch.diag_embed(torch.diagonal(param, dim1=-2, dim2=-1).exp())


def _min_entropy(d: int) -> float:
    return 0.5 * d * PF.LOG_2PI_E  # the entropy of N(0, I): active for about half of the inputs


CASES: list[Case] = [
    Case(
        "entropy diag",
        False,
        _gauss_inputs(False, False),
        lambda lam: (PF.entropy_projection_diag(lam, _min_entropy(lam.shape[-1])),),
        lambda lam: (lam.exp(),),
    ),
    Case(
        "entropy full",
        True,
        _gauss_inputs(True, False),
        lambda p: (PF.entropy_projection(p, _min_entropy(p.shape[-1])),),
        lambda p: (_plain_tril(p),),
    ),
    Case(
        "entropy+KL diag",
        False,
        _gauss_inputs(False, True),
        lambda m, lam, qm, qs: PF.entropy_kl_projection(m, lam, qm, qs, 0.1, 0.05),
        lambda m, lam, qm, qs: (m, lam.exp()),
    ),
    Case(
        "entropy+KL full",
        True,
        _gauss_inputs(True, True),
        lambda m, p, qm, qa: PF.entropy_kl_projection(m, p, qm, qa, 0.1, 0.05),
        lambda m, p, qm, qa: (m, _plain_tril(p)),
    ),
    Case(
        "softmax",
        False,
        lambda batch, n, gen: (torch.randn(batch, max(n, 2), generator=gen) * 3,),
        lambda z: (
            PF.softmax_entropy_projection(z, 0.5 * math.log(z.shape[-1]), method="mixture"),
        ),
        lambda z: (torch.log_softmax(z, -1),),
    ),
    Case(
        "E+KL diag exact",
        False,
        _gauss_inputs(False, True),
        lambda m, lam, qm, qs: PF.entropy_kl_projection(m, lam, qm, qs, 0.1, 0.05, exact=True),
        lambda m, lam, qm, qs: PF.entropy_kl_projection(m, lam, qm, qs, 0.1, 0.05),
    ),
    Case(
        "E+KL full exact",
        True,
        _gauss_inputs(True, True),
        lambda m, p, qm, qa: PF.entropy_kl_projection(m, p, qm, qa, 0.1, 0.05, exact=True),
        lambda m, p, qm, qa: PF.entropy_kl_projection(m, p, qm, qa, 0.1, 0.05),
    ),
    Case(
        "softmax exact",
        False,
        lambda batch, n, gen: (torch.randn(batch, max(n, 2), generator=gen) * 3,),
        lambda z: (PF.softmax_entropy_projection(z, 0.5 * math.log(z.shape[-1]), True, "mixture"),),
        lambda z: (
            PF.softmax_entropy_projection(z, 0.5 * math.log(z.shape[-1]), method="mixture"),
        ),
    ),
]


def _fwd_bwd(fn: Callable[..., Tensors], inputs: Tensors, weights: Tensors, n_grad: int) -> None:
    leaves = [t.requires_grad_(True) if i < n_grad else t for i, t in enumerate(inputs)]
    outs = fn(*leaves)
    loss = sum((o * w).sum() for o, w in zip(outs, weights, strict=True))
    loss.backward()
    for t in leaves[:n_grad]:
        t.grad = None


def _copy(inputs: Tensors, n_grad: int) -> None:
    for t in inputs[:n_grad]:
        t.detach().clone()


def time_case(
    case: Case, batch: int, d: int, repeats: int, seed: int = 0, compiled: bool = False
) -> dict[str, float]:
    """Seconds per call of proj / plain / copy (and, with ``compiled``, of the projection under
    ``torch.compile(fullgraph=True)``, forward and backward) for one configuration.

    They are measured interleaved, ``repeats`` rounds of ~2 ms each, and the minimum over the
    rounds is kept: on a shared machine other processes only ever add time, so the minimum is the
    estimate of the intrinsic cost least disturbed by them (and the ratio of minima is stable).
    The compilation itself happens in the warm-up and is not timed.
    """
    gen = torch.Generator().manual_seed(seed)
    inputs = tuple(t.detach() for t in case.make(batch, d, gen))
    n_grad = 1 if len(inputs) == 1 else 2
    with torch.no_grad():
        outs = case.proj(*inputs)
    weights = tuple(torch.randn(o.shape, generator=gen) for o in outs)
    fns = {
        "proj": lambda: _fwd_bwd(case.proj, inputs, weights, n_grad),
        "plain": lambda: _fwd_bwd(case.plain, inputs, weights, n_grad),
        "copy": lambda: _copy(inputs, n_grad),
    }
    if compiled:
        torch.compiler.reset()  # one compilation per shape, not a recompilation limit
        fused = torch.compile(case.proj, fullgraph=True, dynamic=False)
        fns["compiled"] = lambda: _fwd_bwd(fused, inputs, weights, n_grad)
    for fn in fns.values():  # warm-up
        fn()
    # repeat each call until it takes ~2 ms so that timer resolution does not matter
    inner = {k: 1 for k in fns}
    for k, fn in fns.items():
        t0 = time.perf_counter()
        fn()
        dt = time.perf_counter() - t0
        inner[k] = max(1, min(1000, int(2e-3 / max(dt, 1e-7))))
    samples: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(inner[k]):
                fn()
            samples[k].append((time.perf_counter() - t0) / inner[k])
    return {k: min(v) for k, v in samples.items()}


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[100, 1000, 10_000, 100_000])
    parser.add_argument("--dims", type=int, nargs="+", default=[1, 6, 17, 64])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--cases", nargs="+", default=None, help="names of cases to run")
    parser.add_argument("--max-full-elements", type=int, default=20_000_000)
    parser.add_argument("--quick", action="store_true", help="batches 1e2 and 1e4, 9 repeats")
    parser.add_argument(
        "--compile",
        action="store_true",
        help="also time torch.compile(fullgraph=True) of each layer (eager/compiled column)",
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.batches, args.repeats = [100, 10_000], 9
    torch.set_num_threads(1)
    print(
        f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} thread, float32, CPU; min of {args.repeats} interleaved rounds"
    )
    extra = f"{'compiled ms':>13}{'eager/compiled':>16}" if args.compile else ""
    print(
        f"{'layer':<18}{'batch':>8}{'d':>5}{'proj ms':>10}{'plain ms':>10}{'copy ms':>10}"
        f"{'proj/plain':>12}{'proj/copy':>11}{extra}"
    )
    rows = []
    for case in CASES:
        if args.cases and case.name not in args.cases:
            continue
        for batch in args.batches:
            for d in args.dims:
                if case.full and batch * d * d > args.max_full_elements:
                    print(
                        f"{case.name:<18}{batch:>8}{d:>5}   skipped (batch*d*d > "
                        f"{args.max_full_elements:.0e})"
                    )
                    continue
                t = time_case(case, batch, d, args.repeats, compiled=args.compile)
                row = dict(layer=case.name, batch=batch, d=d, **t)
                rows.append(row)
                extra = ""
                if args.compile:
                    extra = f"{t['compiled'] * 1e3:>13.3f}{t['proj'] / t['compiled']:>16.2f}"
                print(
                    f"{case.name:<18}{batch:>8}{d:>5}{t['proj'] * 1e3:>10.3f}"
                    f"{t['plain'] * 1e3:>10.3f}{t['copy'] * 1e3:>10.3f}"
                    f"{t['proj'] / t['plain']:>12.2f}{t['proj'] / t['copy']:>11.1f}{extra}",
                    flush=True,
                )
    return rows


if __name__ == "__main__":
    main()
