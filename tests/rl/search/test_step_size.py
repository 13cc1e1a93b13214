"""Step-size adaptation (step_size="csa") in ProjectionPS and MORE (CAS-MORE inside the KL bound),
and rank-based utilities: every update keeps KL <= eps and the entropy rule it logs."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from projection_layers.functional import entropy_change_limits
from rl.search import MORE, ProjectionPS
from rl.search.base import CumulativeStepSize, rank_utilities
from tests.gaussians import random_spd
from tests.rl.search.returns import sample_returns

torch.set_num_threads(1)
f64 = torch.float64


def _check_update(info, eps, slack):
    assert bool((info["kl"] <= eps + slack).all()), info["kl"]
    loss, low, high = info["entropy_loss"], info["entropy_low"], info["entropy_high"]
    assert bool((low <= info["entropy_target"]).all() and (info["entropy_target"] <= high).all())
    assert bool((loss >= low - 1e-9).all() and (loss <= high + 1e-9).all()), (loss, low, high)


@given(
    seed=st.integers(0, 2**31 - 1),
    d=st.integers(2, 8),
    k=st.integers(3, 20),
    log_cond=st.floats(0.0, 10.0),
    log_scale=st.floats(-4.0, 4.0),
    eps=st.floats(0.01, 1.0),
    band=st.sampled_from([0.0, 0.05, 1.0]),
    gain=st.sampled_from([0.3, 1.0, 10.0]),
    rank=st.booleans(),
    kind=st.sampled_from(["quadratic", "large_linear", "noise", "heavy", "ties"]),
)
@settings(max_examples=30, deadline=None)
def test_projection_ps_csa_bounds_hold(
    seed, d, k, log_cond, log_scale, eps, band, gain, rank, kind
):
    gen = torch.Generator().manual_seed(seed)
    mean = 10**log_scale * torch.randn(2, d, generator=gen, dtype=f64)
    cov = 10 ** (2 * log_scale) * torch.stack([random_spd(gen, d, log_cond) for _ in range(2)])
    algo = ProjectionPS(
        mean,
        cov,
        eps=eps,
        seed=seed,
        lr=0.1,
        steps=10,
        step_size="csa",
        csa_band=band,
        csa_gain=gain,
        rank_utilities=rank,
    )
    for _ in range(3):
        theta = algo.ask(k)
        info = algo.tell(theta, sample_returns(kind, theta / 10**log_scale, gen))
        _check_update(info, eps, 1e-6 * max(1.0, eps))
        assert bool((info["surrogate_gain"] >= 0).all())


@given(
    seed=st.integers(0, 2**31 - 1),
    d=st.integers(1, 8),
    k=st.integers(3, 30),
    log_cond=st.floats(0.0, 10.0),
    log_scale=st.floats(-4.0, 4.0),
    eps=st.floats(0.01, 2.0),
    band=st.sampled_from([0.0, 0.05, 1.0]),
    gain=st.sampled_from([0.3, 1.0, 10.0]),
    kind=st.sampled_from(["quadratic", "large_linear", "noise", "heavy", "ties"]),
)
@settings(max_examples=60, deadline=None)
def test_cas_more_bounds_hold(seed, d, k, log_cond, log_scale, eps, band, gain, kind):
    gen = torch.Generator().manual_seed(seed)
    mean = 10**log_scale * torch.randn(3, d, generator=gen, dtype=f64)
    cov = 10 ** (2 * log_scale) * torch.stack([random_spd(gen, d, log_cond) for _ in range(3)])
    algo = MORE(mean, cov, eps=eps, seed=seed, step_size="csa", csa_band=band, csa_gain=gain)
    for _ in range(5):
        theta = algo.ask(k)
        info = algo.tell(theta, sample_returns(kind, theta / 10**log_scale, gen))
        _check_update(info, eps, 1e-12)


def test_equality_is_logged_and_held_over_a_run():
    d = 6
    f = lambda th: -(th - 3.0).square().sum(-1)  # noqa: E731
    for cls in (ProjectionPS, MORE):
        kw = {"steps": 20} if cls is ProjectionPS else {}
        algo = cls(
            torch.zeros(2, d, dtype=f64),
            torch.eye(d, dtype=f64).expand(2, d, d),
            eps=0.1,
            seed=0,
            step_size="csa",
            **kw,
        )
        for _ in range(15):
            theta = algo.ask(8)
            info = algo.tell(theta, f(theta))
            torch.testing.assert_close(
                info["entropy_loss"], info["entropy_target"], atol=1e-9, rtol=0
            )
            assert bool((info["kl"] <= 0.1 + 1e-9).all())
        assert algo.last_info is info and "csa_ratio" in info


def test_csa_grows_on_a_straight_path_and_shrinks_on_a_reversing_one():
    d = 5
    lo, hi = entropy_change_limits(0.05, d)
    csa = CumulativeStepSize(1, d, 0.1, f64, gain=1.0)
    assert csa.band_for_update()[0].item() == 0.0  # no information before the first step
    step = torch.zeros(1, d, dtype=f64)
    step[0, 0] = math.sqrt(0.2)  # a whole-budget step (m = eps)
    eye = torch.eye(d, dtype=f64)[None]
    for _ in range(30):
        csa.step(torch.zeros(1, d, dtype=f64), eye, step)
    assert csa.ratio().item() > 2
    assert csa.band_for_update()[0].item() == pytest.approx(lo)  # the largest entropy gain
    csa = CumulativeStepSize(1, d, 0.1, f64, gain=1.0)
    for t in range(30):
        csa.step(torch.zeros(1, d, dtype=f64), eye, step * (-1) ** t)
    assert csa.ratio().item() < 0.5
    assert 0 < csa.band_for_update()[0].item() <= hi  # an entropy loss


def test_rank_utilities_are_invariant_to_monotone_transforms():
    gen = torch.Generator().manual_seed(0)
    f = torch.randn(3, 11, generator=gen, dtype=f64)
    u = rank_utilities(f)
    torch.testing.assert_close(rank_utilities(torch.exp(5 * f) + 7), u)
    torch.testing.assert_close(u.mean(-1), torch.zeros(3, dtype=f64), atol=1e-12, rtol=0)
    torch.testing.assert_close(u.std(-1, correction=0), torch.ones(3, dtype=f64))
    ties = torch.tensor([[1.0, 1.0, 0.0, 0.0]], dtype=f64)
    v = rank_utilities(ties)
    assert v[0, 0] == v[0, 1] and v[0, 2] == v[0, 3] and v[0, 0] > v[0, 2]
    assert bool((rank_utilities(torch.ones(2, 5, dtype=f64)) == 0).all())
    # the whole update is invariant: the same seed and a monotone transform give the same q
    out = []
    for tr in (lambda y: y, lambda y: torch.exp(3 * y)):
        algo = ProjectionPS(
            torch.zeros(3, dtype=f64),
            torch.eye(3, dtype=f64),
            seed=1,
            steps=10,
            rank_utilities=True,
        )
        for _ in range(3):
            theta = algo.ask(7)
            algo.tell(theta, tr(-theta.square().sum(-1)))
        out.append(algo.mean)
    torch.testing.assert_close(out[0], out[1])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"step_size": "fast"}, "step_size must be one of"),
        ({"step_size": "csa", "csa_path": 0.0}, r"csa_path must be in \(0, 1\]"),
        ({"step_size": "csa", "csa_gain": -1.0}, r"csa_gain must be in \(0, inf\)"),
        ({"step_size": "csa", "csa_kl_share": 1.0}, r"csa_kl_share must be in \(0, 1\)"),
        ({"step_size": "csa", "csa_band": -0.1}, r"csa_band must be in \[0, inf\)"),
        ({"step_size": "csa", "csa_normalize": "x"}, "csa_normalize must be one of"),
    ],
)
def test_bad_options_raise(kwargs, match):
    for cls in (ProjectionPS, MORE):
        with pytest.raises(ValueError, match=match):
            cls(torch.zeros(2, dtype=f64), torch.eye(2, dtype=f64), **kwargs)
    with pytest.raises(ValueError, match="exact=True is only available"):
        ProjectionPS(torch.zeros(2), torch.eye(2), step_size="csa", exact=True)


@pytest.mark.parametrize("step_size", ["bound", "csa"])
def test_gradient_start_keeps_the_bounds_and_moves_the_mean_at_once(step_size):
    d = 4
    gen = torch.Generator().manual_seed(3)
    algo = ProjectionPS(
        torch.zeros(d, dtype=f64),
        torch.eye(d, dtype=f64),
        eps=0.1,
        beta=0.05,
        seed=0,
        steps=1,
        start="gradient",
        step_size=step_size,
    )
    for _ in range(5):
        theta = algo.ask(8)
        info = algo.tell(theta, sample_returns("large_linear", theta, gen))
        assert info["kl"] <= 0.1 + 1e-9
        if step_size == "bound":
            assert info["entropy_loss"] <= 0.05 + 1e-9
        else:
            torch.testing.assert_close(info["entropy_loss"], info["entropy_target"])
    with pytest.raises(ValueError, match="start must be one of"):
        ProjectionPS(torch.zeros(2), torch.eye(2), start="middle")
