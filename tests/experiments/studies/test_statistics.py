"""Verdicts of the probability of improvement: intervals against 0.5, and no verdict from fewer
than three runs."""

import pytest

from experiments.studies.statistics import MIN_RUNS_FOR_VERDICT, compare, verdict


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
