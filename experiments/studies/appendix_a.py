r"""Appendix A: the soft-max entropy projection against projected gradient and Lagrange multipliers.

Problem: maximise $J(p) = \sum_i p_i f(i)$ over distributions p on n actions subject to
$\mathcal H(p) \ge \beta$. Three solutions per random problem:

* (a) ``f∘g``: gradient ascent on the logits z of $J(g_\beta(z))$, with
  [`SoftmaxEntropyProjection`][projection_layers.SoftmaxEntropyProjection] as $g_\beta$ (Sec. 6);
* (b) projected gradient: an optimizer step on the logits for $J(\operatorname{softmax}(z))$,
  then the same projection applied to the logits, $z \leftarrow \log g_\beta(z)$ (the
  logits are replaced by the projected log-probabilities), from the projected initial logits;
* (c) the Lagrangian optimum $p_i \propto \exp(f(i)/\eta)$ with $\mathcal H(p_\eta) =
  \beta$, found by bracketing and bisection on $\log\eta$ (`lagrangian_solution()`).

(a) and (b) are also run with the exact-boundary projection (``exact=True``, beyond the paper).
Reported: $\mathrm{KL}(x\|c) = \sum_i x_i\log(x_i/c_i)$ of each final distribution x to (c),
mean and std over the runs (the paper: < 1e-7 for (a), about 0.016 +- 0.014 for (b)), the gap
$J(c) - J(x)$, and the curves of one example run.

Setting (defaults of `Config`, repeated in ``configs/appendix_a.yaml``): n = 10 actions,
$f(i) \sim \mathcal N(0, 1)$ and initial logits $z_0 \sim \mathcal N(0, 1)$, i.i.d. per
run (run k uses seed ``seed + k``), $\beta = 0.9\log n$ (with continuous f the optimum of
the unconstrained problem is one-hot, entropy 0, so the bound is active at the optimum), Adam with
learning rate 0.01 for 10000 iterations for both (a) and (b) (for (b) the same optimizer, whose
state is kept across the projections), 50 runs, everything in float64.

    python -m experiments configs/appendix_a.yaml --workers 2
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from matplotlib.figure import Figure
from torch import Tensor

from experiments.runner import Run
from experiments.studies.plotting import format_mean_std, save_figure, write_table
from projection_layers import SoftmaxEntropyProjection

__all__ = ["METHODS", "Config", "lagrangian_solution", "report", "run", "runs"]

METHODS: dict[str, str] = {
    "a": "(a) f∘g, closed form",
    "b": "(b) projected gradient, closed form",
    "a_exact": "(a) f∘g, exact projection",
    "b_exact": "(b) projected gradient, exact projection",
}
"""Method key -> label; all use the mixture of Sec. 6, ``*_exact`` its exact variant
(``SoftmaxEntropyProjection(beta, exact=True, method="mixture")``)."""


@dataclass
class Config:
    """Settings of the Appendix A study.

    Attributes:
        n: number of actions, ``>= 2``.
        beta_frac: the bound is ``beta = beta_frac * log(n)``, in ``(0, 1)``.
        runs: number of random problems.
        seed: run k uses seed ``seed + k`` for its f and initial logits.
        f_dist: distribution of the f(i): ``normal`` (N(0, f_scale^2)) or ``uniform``
            (U(0, f_scale)).
        f_scale: scale of f, ``> 0``.
        logit_scale: initial logits ~ N(0, logit_scale^2), ``>= 0``.
        optimizer: ``adam`` or ``sgd`` (plain gradient ascent), for (a) and (b).
        lr: learning rate, ``> 0``.
        iterations: optimizer steps, ``>= 1``.
        curve_every: record objective and KL every this many steps, ``>= 1``.
        example: index of the problem whose curves ``appendix_a.png`` shows.
        batch: problems solved together in one run (as a batch of independent rows; the result
            does not depend on it), ``>= 1``.
    """

    n: int = 10
    beta_frac: float = 0.9
    runs: int = 50
    seed: int = 0
    f_dist: Literal["normal", "uniform"] = "normal"
    f_scale: float = 1.0
    logit_scale: float = 1.0
    optimizer: Literal["adam", "sgd"] = "adam"
    lr: float = 0.01
    iterations: int = 10000
    curve_every: int = 20
    example: int = 0
    batch: int = 10

    def __post_init__(self) -> None:
        if self.n < 2:
            raise ValueError(f"n must be >= 2, got {self.n}")
        if not 0.0 < self.beta_frac < 1.0:
            raise ValueError(f"beta_frac must be in (0, 1), got {self.beta_frac}")
        if self.runs < 1:
            raise ValueError(f"runs must be >= 1, got {self.runs}")
        if not self.f_scale > 0:
            raise ValueError(f"f_scale must be > 0, got {self.f_scale}")
        if not self.logit_scale >= 0:
            raise ValueError(f"logit_scale must be >= 0, got {self.logit_scale}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if self.curve_every < 1:
            raise ValueError(f"curve_every must be >= 1, got {self.curve_every}")
        if self.batch < 1:
            raise ValueError(f"batch must be >= 1, got {self.batch}")
        if not 0 <= self.example < self.runs:
            raise ValueError(f"example must be in [0, runs={self.runs}), got {self.example}")

    @property
    def beta(self) -> float:
        """The entropy bound."""
        return self.beta_frac * math.log(self.n)


def _entropy(log_p: Tensor) -> Tensor:
    return -(log_p.exp() * log_p).sum(-1)


def lagrangian_solution(f: Tensor, beta: float, steps: int = 200) -> Tensor:
    r"""The optimum of $\max_p \sum_i p_i f_i$ s.t. $\mathcal H(p)\ge\beta$.

    Where the bound is active the optimum is $p_\eta \propto \exp(f/\eta)$ with
    $\mathcal H(p_\eta) = \beta$. $\mathcal H(p_\eta)$ increases with $\eta$ from
    $\log k$ ($\eta\to 0$: uniform on the k maximisers of f) to $\log n$, so
    $t = \log\eta$ is bracketed by stepping out from $\log(\max f - \min f)$ and then
    bisected ``steps`` times (to the last bit in float64). If $\beta \le \log k$ (ties, or
    $\beta \le 0$) the bound is not active: every distribution on the maximisers with
    entropy at least $\beta$ is optimal, and the uniform one (the one of largest entropy,
    the limit of $p_\eta$) is returned. $\beta \ge \log n$ gives the uniform
    distribution.

    Args:
        f: rewards ``[n]``, finite.
        beta: the bound.
        steps: bisection steps on $\log\eta$.

    Returns:
        Log-probabilities ``[n]``.

    Raises:
        ValueError: if ``f`` is not a finite 1-D tensor.
    """
    if f.dim() != 1 or f.numel() < 1 or not bool(torch.isfinite(f).all()):
        raise ValueError(f"f must be a finite 1-D tensor, got shape {tuple(f.shape)}")
    n = f.numel()
    top = f.max()
    ties = f == top
    k = int(ties.sum())
    if beta >= math.log(n):
        return torch.full_like(f, -math.log(n))
    if beta <= math.log(k):
        return torch.where(ties, torch.full_like(f, -math.log(k)), torch.full_like(f, -math.inf))
    shifted = f - top

    def entropy_at(t: float) -> float:
        return float(_entropy(torch.log_softmax(shifted / math.exp(t), -1)))

    t0 = math.log(float(top - f.min()))
    lo, hi = t0, t0
    while entropy_at(lo) >= beta:  # H -> log k < beta as t -> -inf
        lo -= 1.0
    while entropy_at(hi) <= beta:  # H -> log n > beta as t -> +inf
        hi += 1.0
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if entropy_at(mid) < beta:
            lo = mid
        else:
            hi = mid
    return torch.log_softmax(shifted / math.exp(0.5 * (lo + hi)), -1)


def runs(cfg: Config) -> list[Run]:
    """Problems ``0 .. runs-1`` in chunks of ``batch``; problem k has seed ``cfg.seed + k``."""
    out = []
    for start in range(0, cfg.runs, cfg.batch):
        problems = list(range(start, min(start + cfg.batch, cfg.runs)))
        out.append(Run.make(cfg.seed + start, first=problems[0], last=problems[-1]))
    return out


def _problem(cfg: Config, k: int) -> tuple[Tensor, Tensor]:
    """f and the initial logits of problem k (from seed ``cfg.seed + k`` alone)."""
    gen = torch.Generator().manual_seed(cfg.seed + k)
    dtype = torch.float64
    if cfg.f_dist == "normal":
        f = torch.randn(cfg.n, generator=gen, dtype=dtype) * cfg.f_scale
    else:
        f = torch.rand(cfg.n, generator=gen, dtype=dtype) * cfg.f_scale
    return f, torch.randn(cfg.n, generator=gen, dtype=dtype) * cfg.logit_scale


def _optimizer(cfg: Config, params: list[Tensor]) -> torch.optim.Optimizer:
    if cfg.optimizer == "adam":
        return torch.optim.Adam(params, lr=cfg.lr)
    return torch.optim.SGD(params, lr=cfg.lr)


def _kl_rows(log_p: Tensor, log_q: Tensor) -> list[float]:
    """KL(p || q) per row, with 0 log 0 = 0."""
    p = log_p.exp()
    return torch.where(p > 0, p * (log_p - log_q), torch.zeros_like(p)).sum(-1).tolist()


def _solve(
    cfg: Config, method: str, f: Tensor, z0: Tensor, log_c: Tensor, writer: Any
) -> dict[str, Any]:
    """Runs (a) or (b), closed form or exact, on a batch of problems (rows of f, z0).

    The rows are independent (the loss is their sum; Adam and SGD act per coordinate), so this
    is the same as solving each problem alone.
    """
    proj = SoftmaxEntropyProjection(cfg.beta, exact=method.endswith("exact"), method="mixture")
    composed = method.startswith("a")
    z = (z0.clone() if composed else proj(z0).detach()).requires_grad_(True)
    opt = _optimizer(cfg, [z])
    objective: list[list[float]] = []
    kl: list[list[float]] = []

    def record(log_p: Tensor, step: int) -> None:
        objective.append((log_p.exp() * f).sum(-1).tolist())
        kl.append(_kl_rows(log_p, log_c))
        if writer is not None:
            writer.add_scalar(f"{method}/objective_mean", sum(objective[-1]) / len(f), step)
            writer.add_scalar(f"{method}/kl_to_lagrangian_max", max(kl[-1]), step)

    record(proj(z.detach()), 0)
    for step in range(1, cfg.iterations + 1):
        log_p = proj(z) if composed else torch.log_softmax(z, -1)
        loss = -(log_p.exp() * f).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if not composed:
            with torch.no_grad():
                z.copy_(proj(z))
        if step % cfg.curve_every == 0 or step == cfg.iterations:
            with torch.no_grad():
                record(proj(z), step)
    with torch.no_grad():
        log_p = proj(z)
    entropy = _entropy(log_p).tolist()
    return {
        "objective": [list(c) for c in zip(*objective, strict=True)],
        "kl": [list(c) for c in zip(*kl, strict=True)],
        "entropy": entropy,
        "probs": log_p.exp().tolist(),
    }


def run(cfg: Config, run: Run, writer: Any) -> dict[str, Any]:
    """Solves problems ``first .. last`` with (c) and the four variants of (a) and (b).

    Returns:
        ``{"steps": [recorded steps], "beta": float, "problems": [{"problem": k, "f": [n],
        "lagrangian": {objective, entropy, probs}, "methods": {key: {objective [steps],
        kl [steps], final_kl, final_objective, final_entropy, probs}}}]}``.
    """
    ks = list(range(run.params["first"], run.params["last"] + 1))
    pairs = [_problem(cfg, k) for k in ks]
    f = torch.stack([p[0] for p in pairs])
    z0 = torch.stack([p[1] for p in pairs])
    log_c = torch.stack([lagrangian_solution(row, cfg.beta) for row in f])
    steps = [0] + [s for s in range(1, cfg.iterations + 1) if s % cfg.curve_every == 0]
    if steps[-1] != cfg.iterations:
        steps.append(cfg.iterations)
    solved = {key: _solve(cfg, key, f, z0, log_c, writer) for key in METHODS}
    problems = []
    for i, k in enumerate(ks):
        methods = {}
        for key, m in solved.items():
            methods[key] = {
                "objective": m["objective"][i],
                "kl": m["kl"][i],
                "final_kl": m["kl"][i][-1],
                "final_objective": m["objective"][i][-1],
                "final_entropy": m["entropy"][i],
                "probs": m["probs"][i],
            }
        problems.append(
            {
                "problem": k,
                "f": f[i].tolist(),
                "lagrangian": {
                    "objective": float((log_c[i].exp() * f[i]).sum()),
                    "entropy": float(_entropy(log_c[i])),
                    "probs": log_c[i].exp().tolist(),
                },
                "methods": methods,
            }
        )
    return {"steps": steps, "beta": cfg.beta, "problems": problems}


RESULT_KEYS: tuple[str, ...] = ("problems", "steps")
"""The keys of a result that the report reads (a record without one is rerun)."""


def _example_figure(cfg: Config, res: dict[str, Any], steps: list[int], path: Path) -> None:
    fig = Figure(figsize=(11.0, 4.0), layout="constrained")
    ax_obj, ax_kl = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    styles = {"a": "-", "b": "-", "a_exact": "--", "b_exact": "--"}
    for key, label in METHODS.items():
        m = res["methods"][key]
        ax_obj.plot(steps, m["objective"], styles[key], label=label)
        ax_kl.plot(steps, [max(v, 1e-18) for v in m["kl"]], styles[key], label=label)
    ax_obj.axhline(res["lagrangian"]["objective"], color="k", lw=1, label="(c) Lagrangian optimum")
    lagr = res["lagrangian"]["objective"]
    lows = [min(res["methods"][k]["objective"][len(steps) // 20 :]) for k in METHODS]
    ax_obj.set_ylim(min(lows) - 0.05 * (lagr - min(lows) + 1e-3), lagr + 0.05 * abs(lagr) + 1e-3)
    ax_obj.set_xscale("symlog", linthresh=10)
    ax_obj.set_xlabel("iteration")
    ax_obj.set_ylabel(r"$\sum_i p_i f(i)$")
    ax_obj.set_title(f"Example run (problem {res['problem']}), n={cfg.n}, beta={cfg.beta:.3g}")
    ax_obj.legend(fontsize=8)
    ax_kl.set_xscale("symlog", linthresh=10)
    ax_kl.set_yscale("log")
    ax_kl.set_xlabel("iteration")
    ax_kl.set_ylabel("KL(x || (c)) (floored at 1e-18)")
    ax_kl.set_title("KL to the Lagrangian optimum")
    for ax in (ax_obj, ax_kl):
        ax.set_xlim(left=0)
        ax.grid(True, alpha=0.3)
    save_figure(fig, path, dpi=120)


def report(cfg: Config, results: dict[str, dict], outdir: Path) -> None:
    """Writes ``appendix_a.md`` (the table, also printed), ``appendix_a.png`` (the example run)
    and ``appendix_a_kl.png`` (KL to (c) per iteration: median and 10-90 % over the problems).

    Args:
        cfg: the config.
        results: run id -> result of `run()`.
        outdir: where to write.
    """
    res = [p for r in results.values() for p in r["problems"]]
    steps = next(iter(results.values()))["steps"]
    beta = cfg.beta
    rows = []
    for key, label in METHODS.items():
        kls = [r["methods"][key]["final_kl"] for r in res]
        gaps = [r["lagrangian"]["objective"] - r["methods"][key]["final_objective"] for r in res]
        slack = [r["methods"][key]["final_entropy"] - beta for r in res]
        rows.append(
            [
                label,
                len(res),
                format_mean_std(kls),
                f"{sorted(kls)[len(kls) // 2]:.3g}",
                f"{max(kls):.3g}",
                format_mean_std(gaps),
                f"{min(slack):.2g} / {max(slack):.2g}",
            ]
        )
    text = write_table(
        outdir / "appendix_a.md",
        [
            "method",
            "problems",
            "KL(x || c) mean ± std",
            "median",
            "max",
            "J(c) - J(x) mean ± std",
            "H(x) - beta min / max",
        ],
        rows,
        title=(
            f"Appendix A: n={cfg.n}, beta={cfg.beta_frac:g} log n, f ~ {cfg.f_dist}, "
            f"{cfg.optimizer} lr={cfg.lr:g}, {cfg.iterations} iterations"
        ),
    )
    print(text)
    by_id = {r["problem"]: r for r in res}
    example = by_id.get(cfg.example, res[0])
    _example_figure(cfg, example, steps, outdir / "appendix_a.png")
    _kl_figure(res, steps, outdir / "appendix_a_kl.png")


def _kl_figure(res: list[dict[str, Any]], steps: list[int], path: Path) -> None:
    """KL to (c) per iteration: median and 10-90 % band over the problems, log scale."""
    fig = Figure(figsize=(6.5, 4.0), layout="constrained")
    ax = fig.add_subplot()
    for i, (key, label) in enumerate(METHODS.items()):
        kl = torch.tensor([r["methods"][key]["kl"] for r in res]).clamp_min(1e-18)
        q = torch.quantile(kl, torch.tensor([0.1, 0.5, 0.9], dtype=kl.dtype), dim=0)
        style = "--" if key.endswith("exact") else "-"
        ax.plot(steps, q[1], style, color=f"C{i}", label=label)
        ax.fill_between(steps, q[0], q[2], color=f"C{i}", alpha=0.2)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("KL(x || (c)) (floored at 1e-18)")
    ax.set_title(f"KL to the Lagrangian optimum: median, 10-90 % of {len(res)} problems")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, path, dpi=120)
