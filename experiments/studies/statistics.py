r"""Claims about learning, judged over seeds with intervals: ``rliable``'s interquartile mean
(IQM) and probability of improvement, with stratified-bootstrap confidence intervals.

For two variants X and Y with final scores $x_{m,i}$, $y_{m,j}$ on tasks $m = 1..M$ (runs i, j),
the probability of improvement is
$P(X > Y) = \frac1M\sum_m \frac1{N_xN_y}\sum_{i,j}[\mathbb 1(x_{m,i} > y_{m,j}) +
\tfrac12\mathbb 1(x_{m,i} = y_{m,j})]$ (Agarwal et al., *Deep reinforcement learning at the edge
of the statistical precipice*, 2021); the claim "X improves on Y" holds when the whole 95%
interval of $P(X > Y)$ lies above 0.5, and "X is worse" when it lies below, given at least
`MIN_RUNS_FOR_VERDICT` runs of each per task. The IQM is the mean of
the middle 50% of the runs (per task; reported per task, since returns of different tasks are
on different scales). `mean_interval()` gives the plain mean of one set of values with the same
bootstrap, for studies whose statistic is a mean (ECDF areas over problems, returns beside
published means, paired differences).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "MIN_RUNS_FOR_VERDICT",
    "Comparison",
    "compare",
    "comparison_figure",
    "comparison_table",
    "interquartile_means",
    "mean_interval",
    "verdict",
]


MIN_RUNS_FOR_VERDICT = 3
"""Runs of each variant per task below which no verdict is given. When every run of X ends
above every run of Y, every bootstrap resample says so too and the interval shrinks to
$[1, 1]$, whatever the number of runs; the exact (Mann-Whitney) chance of that ordering under no
difference is $1/\binom{2n}{n}$: 1/2 for one run each, 1/6 for two, 1/20 for three, the fewest
at which it falls to 5%."""


@dataclass(frozen=True)
class Comparison:
    """The probability that variant ``x`` improves on ``y``, with its interval.

    Attributes:
        x: the candidate (e.g. ``PPO-Inq``).
        y: the baseline (e.g. ``PPO``).
        probability: the point estimate of $P(X > Y)$.
        low: lower end of its 95% stratified-bootstrap interval.
        high: upper end.
        runs: number of runs of x and y per task (the smaller of the two counts).
    """

    x: str
    y: str
    probability: float
    low: float
    high: float
    runs: int


def verdict(comparison: Comparison) -> str:
    """``"X better"`` if the interval lies above 0.5, ``"X worse"`` below, else ``"no
    difference shown"``; ``"too few runs (n < 3)"`` with fewer than `MIN_RUNS_FOR_VERDICT`
    runs per task."""
    if comparison.runs < MIN_RUNS_FOR_VERDICT:
        return f"too few runs ({comparison.runs} < {MIN_RUNS_FOR_VERDICT})"
    if comparison.low > 0.5:
        return f"{comparison.x} better"
    if comparison.high < 0.5:
        return f"{comparison.x} worse"
    return "no difference shown"


@contextmanager
def _seeded_bootstrap(seed: int) -> Iterator[None]:
    """Seeds rliable's resampling and restores NumPy's global state afterwards.

    rliable's `StratifiedBootstrap` draws its indices from the global ``np.random``, not from
    the ``random_state`` it is given, so without this the intervals change from one process to
    the next.
    """
    state = np.random.get_state()  # noqa: NPY002 (rliable reads the legacy global state)
    np.random.seed(seed)  # noqa: NPY002
    try:
        with warnings.catch_warnings():  # arch deprecates the RandomState that rliable passes
            warnings.simplefilter("ignore", FutureWarning)
            yield
    finally:
        np.random.set_state(state)  # noqa: NPY002


def _matrix(scores: Sequence[Sequence[float]]) -> np.ndarray:
    """Per-task runs ``[tasks][runs]`` as rliable's ``[runs, tasks]`` (tasks must have equal
    run counts: the longer ones are cut to the shortest, NaN runs dropped first)."""
    cleaned = [[float(v) for v in task if np.isfinite(v)] for task in scores]
    n = min(len(t) for t in cleaned)
    if n == 0:
        raise ValueError("every task needs at least one finite score")
    return np.array([t[:n] for t in cleaned], dtype=float).T


def compare(
    scores: dict[str, Sequence[Sequence[float]]],
    pairs: Sequence[tuple[str, str]],
    reps: int = 2000,
    seed: int = 0,
) -> list[Comparison]:
    """The probability of improvement of each ``(x, y)`` pair with stratified-bootstrap CIs.

    Args:
        scores: variant -> per-task final scores ``[tasks][runs]`` (the same tasks in the same
            order for every variant).
        pairs: ``(x, y)``: does x improve on y?
        reps: bootstrap resamples.
        seed: seed of the bootstrap.

    Returns:
        One [`Comparison`][experiments.studies.statistics.Comparison] per pair whose variants
        both have scores (others are skipped).
    """
    from rliable import library as rly
    from rliable import metrics

    out = []
    for x, y in pairs:
        if x not in scores or y not in scores:
            continue
        mx, my = _matrix(scores[x]), _matrix(scores[y])
        with _seeded_bootstrap(seed):
            point, interval = rly.get_interval_estimates(
                {"p": (mx, my)},
                metrics.probability_of_improvement,
                reps=reps,
                random_state=np.random.RandomState(seed),
            )
        low, high = np.asarray(interval["p"]).reshape(2)
        out.append(
            Comparison(x, y, float(point["p"]), float(low), float(high), min(len(mx), len(my)))
        )
    return out


def _interval(
    runs: np.ndarray, aggregate: Callable[[np.ndarray], float], reps: int, seed: int
) -> tuple[float, float, float]:
    """``(point, low, high)`` of ``aggregate`` over ``runs`` ``[runs, tasks]`` with its 95%
    stratified-bootstrap interval."""
    from rliable import library as rly

    with _seeded_bootstrap(seed):
        point, interval = rly.get_interval_estimates(
            {"v": runs},
            lambda x: np.array([aggregate(x)]),
            reps=reps,
            random_state=np.random.RandomState(seed),
        )
    low, high = np.asarray(interval["v"]).reshape(2)
    return float(point["v"][0]), float(low), float(high)


def interquartile_means(
    scores: dict[str, Sequence[Sequence[float]]], reps: int = 2000, seed: int = 0
) -> dict[str, list[tuple[float, float, float]]]:
    """Per variant and task: ``(IQM, low, high)`` with a 95% bootstrap interval over runs."""
    from rliable import metrics

    return {
        name: [_interval(_matrix([task]), metrics.aggregate_iqm, reps, seed) for task in tasks]
        for name, tasks in scores.items()
    }


def mean_interval(
    values: Sequence[float], reps: int = 2000, seed: int = 0
) -> tuple[float, float, float]:
    """``(mean, low, high)`` of ``values`` (NaN dropped) with a 95% bootstrap interval (rliable's
    stratified bootstrap with one stratum).

    Raises:
        ValueError: if no value is finite.
    """
    from rliable import metrics

    return _interval(_matrix([values]), metrics.aggregate_mean, reps, seed)


def comparison_table(comparisons: Sequence[Comparison]) -> tuple[list[str], list[list[str]]]:
    """Markdown table headers and rows: the pair, $P(X>Y)$ with its interval, the verdict."""
    headers = ["X", "Y", "runs", "P(X > Y) [95% CI]", "verdict"]
    rows = [
        [
            c.x,
            c.y,
            str(c.runs),
            f"{c.probability:.2f} [{c.low:.2f}, {c.high:.2f}]",
            verdict(c),
        ]
        for c in comparisons
    ]
    return headers, rows


def comparison_figure(comparisons: Sequence[Comparison], path: Path, title: str = "") -> None:
    """Draws each pair's probability of improvement with its interval against 0.5."""
    from matplotlib.figure import Figure

    from experiments.studies.plotting import save_figure

    fig = Figure(figsize=(6.5, 0.45 * max(len(comparisons), 1) + 1.4), layout="constrained")
    ax = fig.subplots()
    for i, c in enumerate(comparisons):
        judged = c.runs >= MIN_RUNS_FOR_VERDICT
        color = "C2" if judged and c.low > 0.5 else "C3" if judged and c.high < 0.5 else "C7"
        ax.plot([c.low, c.high], [i, i], color=color, lw=5, solid_capstyle="butt", alpha=0.7)
        # a point interval (every run of X below every run of Y) stays visible at the axis' edge
        ax.plot([c.probability], [i], "o", color=color, ms=6, clip_on=False)
        ax.plot([c.probability], [i], "k|", ms=12, clip_on=False)
    ax.axvline(0.5, color="k", ls="--", lw=0.8)
    ax.set_yticks(range(len(comparisons)), [f"P({c.x} > {c.y})" for c in comparisons])
    ax.set_xlim(0.0, 1.0)
    ax.set_xlabel("probability of improvement\n(95% stratified-bootstrap CI)")
    ax.invert_yaxis()
    if title:
        ax.set_title(title, fontsize="small")
    save_figure(fig, path)
