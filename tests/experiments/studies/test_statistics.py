# ruff: noqa: NPY002  (rliable resamples with the legacy global state, which these tests vary)
"""Verdicts of the probability of improvement: intervals against 0.5, no verdict from fewer
than three runs, and intervals that the seed alone decides."""

import numpy as np
import pytest

from experiments.studies.statistics import (
    MIN_RUNS_FOR_VERDICT,
    compare,
    interquartile_means,
    verdict,
)


def _verdict(x_runs, y_runs):
    (comparison,) = compare({"X": [x_runs], "Y": [y_runs]}, [("X", "Y")], reps=500)
    return comparison, verdict(comparison)


@pytest.mark.parametrize("n", [1, 2])
def test_separated_runs_below_three_get_no_verdict(n):
    comparison, text = _verdict([10.0 + i for i in range(n)], [float(i) for i in range(n)])
    assert (comparison.probability, comparison.low, comparison.high) == (1.0, 1.0, 1.0)
    assert text == f"too few runs ({n} < {MIN_RUNS_FOR_VERDICT})"


def test_three_separated_runs_decide_both_ways():
    assert _verdict([10.0, 11.0, 12.0], [0.0, 1.0, 2.0])[1] == "X better"
    assert _verdict([0.0, 1.0, 2.0], [10.0, 11.0, 12.0])[1] == "X worse"


def test_overlapping_runs_show_no_difference():
    comparison, text = _verdict([0.0, 2.0, 4.0, 6.0], [1.0, 3.0, 5.0, 7.0])
    assert comparison.low < 0.5 < comparison.high
    assert text == "no difference shown"


def test_intervals_depend_on_the_seed_only():
    rng = np.random.default_rng(0)
    scores = {"X": rng.normal(size=(2, 10)).tolist(), "Y": rng.normal(size=(2, 10)).tolist()}

    def both(seed):
        return compare(scores, [("X", "Y")], reps=300, seed=seed), interquartile_means(
            scores, reps=300, seed=seed
        )

    np.random.seed(1)
    first = both(0)
    np.random.seed(2)  # another global NumPy state: same intervals
    assert both(0) == first
    assert both(1) != first
    np.random.seed(3)
    state = np.random.get_state()[1].copy()
    both(0)
    assert (np.random.get_state()[1] == state).all()  # the caller's global state is untouched
