"""Every searcher takes the same steps on f and on c * f, for any finite scale c > 0."""

import math
from fractions import Fraction

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rl.search import MORE, REPS, ProjectionPS
from rl.search.base import standardize

torch.set_num_threads(1)
f64 = torch.float64

ALGOS = {
    "ProjectionPS": lambda m, c: ProjectionPS(m, c, eps=0.1, beta=0.05, steps=20, seed=0),
    "REPS": lambda m, c: REPS(m, c, eps=0.1, seed=0),
    "MORE": lambda m, c: MORE(m, c, eps=0.1, beta=0.05, seed=0),
}


def _objective(theta):
    return -(theta - torch.tensor([1.0, -2.0, 0.5], dtype=f64)).square().sum(-1) + 3.0


def _run(name, scale, updates=3):
    b, d = 4, 3
    algo = ALGOS[name](torch.zeros(b, d), torch.eye(d).expand(b, d, d))
    for _ in range(updates):
        theta = algo.ask(9)
        info = algo.tell(theta, scale * _objective(theta))
    return algo, info


@given(
    exponent=st.integers(-300, 300),
    seed=st.integers(0, 2**31 - 1),
    k=st.integers(2, 30),
    offset=st.sampled_from([0.0, 1.0, -1e3]),
)
@settings(max_examples=200, deadline=None)
def test_standardize_is_scale_free_and_exact(exponent, seed, k, offset):
    gen = torch.Generator().manual_seed(seed)
    f = torch.randn(3, k, generator=gen, dtype=f64) + offset
    c = 10.0**exponent
    y, mean, scale = standardize(f)
    yc, mean_c, scale_c = standardize(c * f)
    # everything to a few rounding errors of the largest return (the information in c * f)
    ulp = 8 * torch.finfo(f64).eps * f.abs().amax(-1, keepdim=True)
    ref_mean, ref_std = _exact_mean_std(f)
    for m, s in ((mean, scale), (mean_c / c, scale_c / c)):
        assert bool(((m - ref_mean).abs() <= ulp).all())
        assert bool(((s - ref_std).abs() <= ulp).all())
    # the definition y = (f - mean) / std, against exact rational arithmetic, for f and c * f
    for out in (y, yc):
        assert bool(((out - (f - ref_mean) / ref_std).abs() <= 2 * ulp / ref_std).all())


def _exact_mean_std(f):
    mean, std = [], []
    for row in f.tolist():
        values = [Fraction(v) for v in row]
        m = sum(values) / len(values)
        mean.append(float(m))
        std.append(math.sqrt(sum((v - m) ** 2 for v in values) / len(values)))
    return torch.tensor(mean, dtype=f64)[:, None], torch.tensor(std, dtype=f64)[:, None]


def test_standardize_at_the_ends_of_the_float_range():
    big = torch.finfo(f64).max
    f = torch.tensor([[-big, big, 0.0, 0.5 * big], [5e-324, 1e-323, 0.0, 5e-324]], dtype=f64)
    y, mean, scale = standardize(f)
    assert bool(torch.isfinite(y).all() and torch.isfinite(mean).all())
    assert bool(torch.isfinite(scale).all() and (scale > 0).all())
    ref = f[0] / big  # the same returns, in range: the first row is their scaled copy
    torch.testing.assert_close(y[0], (ref - ref.mean()) / ref.std(correction=0))
    assert float(y[1].abs().max()) > 0.5  # subnormal returns that differ still vary


@pytest.mark.parametrize("value", [0.0, 7.0, -1e300, 1e-300, torch.finfo(f64).max])
def test_standardize_constant_returns(value):
    y, mean, scale = standardize(torch.full((2, 5), value, dtype=f64))
    assert torch.equal(y, torch.zeros(2, 5, dtype=f64))
    torch.testing.assert_close(mean, torch.full((2, 1), value, dtype=f64), rtol=1e-15, atol=0)
    assert torch.equal(scale, torch.ones(2, 1, dtype=f64))


@pytest.mark.parametrize("name", ALGOS)
@given(exponent=st.integers(-300, 300))
@settings(max_examples=12, deadline=None)
def test_same_steps_on_scaled_returns(name, exponent):
    ref, ref_info = _run(name, 1.0)
    algo, info = _run(name, 10.0**exponent)
    # the reference moved (the search is not trivially scale free by standing still)
    assert float((ref.mean - torch.zeros(3, dtype=f64)).norm(dim=-1).min()) > 0.1
    torch.testing.assert_close(algo.mean, ref.mean, rtol=1e-7, atol=1e-9)
    torch.testing.assert_close(algo.cov, ref.cov, rtol=1e-7, atol=1e-9)
    torch.testing.assert_close(info["kl"], ref_info["kl"], rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("name", ALGOS)
@pytest.mark.parametrize("value", [0.0, 3.0, 1e300, -1e-300])
def test_constant_returns_keep_the_distribution(name, value):
    """Equal returns carry no information: every searcher keeps q (REPS: uniform weights)."""
    b, d = 2, 3
    mean, cov = torch.ones(b, d, dtype=f64), 2.0 * torch.eye(d, dtype=f64).expand(b, d, d)
    algo = ALGOS[name](mean, cov)
    theta = algo.ask(6)
    info = algo.tell(theta, torch.full((b, 6), value, dtype=f64))
    if name == "REPS":
        torch.testing.assert_close(info["weights"], torch.full((b, 6), 1 / 6, dtype=f64))
        torch.testing.assert_close(algo.mean, theta.mean(-2))
    else:
        torch.testing.assert_close(algo.mean, mean, atol=1e-9, rtol=0)
        torch.testing.assert_close(algo.cov, cov, atol=1e-8, rtol=0)
        assert float(info["kl"].max()) < 1e-12
    assert math.isfinite(float(info["objective"].abs().max()))


@pytest.mark.parametrize("name", ALGOS)
def test_returns_up_to_the_largest_float(name):
    """Returns of both signs up to the largest float (their range overflows) give the update of
    the same returns scaled to [-1, 1]."""
    b, d = 4, 3
    runs = []
    for top in (1.0, torch.finfo(f64).max):
        algo = ALGOS[name](torch.zeros(b, d), torch.eye(d).expand(b, d, d))
        theta = algo.ask(9)
        f = _objective(theta)
        f = f - f.median(-1, keepdim=True).values
        algo.tell(theta, f / f.abs().amax(-1, keepdim=True) * top)
        runs.append(algo)
    assert float(runs[0].mean.norm(dim=-1).min()) > 0.1
    torch.testing.assert_close(runs[1].mean, runs[0].mean, rtol=1e-7, atol=1e-9)
    torch.testing.assert_close(runs[1].cov, runs[0].cov, rtol=1e-7, atol=1e-9)
