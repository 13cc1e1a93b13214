"""The soft-max entropy projection of Sec. 6."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.distributions import Categorical

from projection_layers import SoftmaxEntropyProjection
from projection_layers import functional as PF


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(1, 200),
    seed=st.integers(0, 2**31 - 1),
    scale=st.sampled_from([0.0, 0.1, 1.0, 10.0, 1e4]),
    frac=st.floats(-0.5, 1.0),
    dtype=st.sampled_from([torch.float32, torch.float64]),
)
def test_bound_holds_and_feasible_logits_are_unchanged(n, seed, scale, frac, dtype):
    gen = torch.Generator().manual_seed(seed)
    logits = (torch.randn(32, n, generator=gen, dtype=torch.float64) * scale).to(dtype)
    beta = frac * math.log(n)
    log_p = PF.softmax_entropy_projection(logits, beta, method="mixture")
    assert log_p.dtype == dtype and torch.isfinite(log_p).all()
    # checked with torch.distributions, in float64
    entropy = Categorical(logits=log_p.double()).entropy()
    tol = 1e-10 if dtype == torch.float64 else 2e-5 * max(1.0, math.log(max(n, 2)))
    assert (entropy >= beta - tol).all()
    total = log_p.double().exp().sum(-1)
    ulp = 2.0**-53 if dtype == torch.float64 else 2.0**-24
    assert (total - 1).abs().max() <= 4 * n * ulp  # normalised up to the rounding of n terms
    feasible = Categorical(logits=logits.double()).entropy() >= beta
    torch.testing.assert_close(log_p[feasible], torch.log_softmax(logits, -1)[feasible])


def test_closed_form_alpha_matches_the_paper():
    logits = torch.tensor([[5.0, 0.0, -1.0, 0.0]], dtype=torch.float64)
    beta = 1.0
    r = torch.softmax(logits, -1)
    h = -(r * r.log()).sum()
    alpha = (math.log(4) - beta) / (math.log(4) - h)
    expected = alpha * r + (1 - alpha) / 4
    torch.testing.assert_close(
        PF.softmax_entropy_projection(logits, beta, method="mixture").exp(), expected
    )


def test_per_state_bounds_broadcast():
    logits = torch.tensor([[8.0, 0.0, 0.0], [8.0, 0.0, 0.0]])
    beta = torch.tensor([0.1, 1.0])
    ent = PF.softmax_entropy(PF.softmax_entropy_projection(logits, beta, method="mixture"))
    assert ent[0] >= 0.1 - 1e-6 and ent[1] >= 1.0 - 1e-6


def test_extreme_logits_finite_values_and_gradients():
    for dtype in (torch.float32, torch.float64):
        logits = torch.tensor([[1e4, -1e4, 0.0, 3.0], [-1e4, -1e4, -1e4, 1e4]], dtype=dtype)
        logits.requires_grad_(True)
        for beta in (-1.0, 0.0, 0.5, math.log(4)):
            log_p = PF.softmax_entropy_projection(logits, beta, method="mixture")
            (log_p * torch.arange(4, dtype=dtype)).sum().backward()
            assert torch.isfinite(log_p).all() and torch.isfinite(logits.grad).all()
            logits.grad = None
            # second derivatives (TRPO's Fisher-vector products) are finite too
            lp = PF.softmax_entropy_projection(logits, beta, method="mixture")
            (g,) = torch.autograd.grad((lp.exp() * lp).sum(), logits, create_graph=True)
            (gg,) = torch.autograd.grad(g.square().sum(), logits)
            assert torch.isfinite(gg).all()


def test_gradcheck_and_gradgradcheck_float64():
    gen = torch.Generator().manual_seed(0)
    logits = (torch.randn(4, 5, generator=gen, dtype=torch.float64) * 3).requires_grad_(True)
    for beta in (0.1, 1.2, 1.6):  # mixed active / inactive rows, then all active

        def f(z, beta=beta):
            return PF.softmax_entropy_projection(z, beta, method="mixture")

        assert torch.autograd.gradcheck(f, (logits,))
        assert torch.autograd.gradgradcheck(f, (logits,))


def test_gradient_ascent_through_the_layer_stays_feasible():
    f = torch.tensor([1.0, 0.5, -0.3, 2.0, 0.0])
    logits = torch.zeros(5, requires_grad=True)
    proj = SoftmaxEntropyProjection(min_entropy=1.0, method="mixture")
    opt = torch.optim.Adam([logits], lr=0.2)
    for _ in range(300):
        objective = (proj(logits).exp() * f).sum()
        opt.zero_grad()
        (-objective).backward()
        opt.step()
        assert PF.softmax_entropy(proj(logits)) >= 1.0 - 1e-6


def test_vmap_and_module_state():
    gen = torch.Generator().manual_seed(1)
    logits = torch.randn(6, 4, generator=gen) * 5
    proj = SoftmaxEntropyProjection(0.8, method="mixture")
    torch.testing.assert_close(torch.func.vmap(proj)(logits), proj(logits))
    assert proj.min_entropy == pytest.approx(0.8)
    assert list(proj.state_dict()) == ["_min_entropy"]
    proj.min_entropy = 0.2
    assert proj.min_entropy == pytest.approx(0.2)


def test_bad_arguments():
    with pytest.raises(ValueError, match=r"min_entropy must be <= log\(n\)"):
        PF.softmax_entropy_projection(torch.zeros(2, 3), 1.2)
    with pytest.raises(ValueError, match=r"min_entropy must be <= log\(n\)"):
        SoftmaxEntropyProjection(2.0)(torch.zeros(3))
    with pytest.raises(ValueError, match=r"logits"):
        PF.softmax_entropy_projection(torch.tensor(1.0), 0.0)


def test_module_bound_follows_every_change_of_its_buffer():
    import copy

    proj = SoftmaxEntropyProjection(0.8)
    assert proj.min_entropy == pytest.approx(0.8)  # cached as a float from here on
    proj._min_entropy.fill_(0.3)  # in place
    assert proj.min_entropy == pytest.approx(0.3)
    proj.load_state_dict({"_min_entropy": torch.tensor(0.1, dtype=torch.float64)})
    assert proj.min_entropy == pytest.approx(0.1)
    proj.min_entropy = 0.6
    twin = copy.deepcopy(proj)
    twin.min_entropy = 0.2
    assert (proj.min_entropy, twin.min_entropy) == (pytest.approx(0.6), pytest.approx(0.2))
    proj.to(torch.float64)
    assert proj.min_entropy == pytest.approx(0.6)
    proj.min_entropy = torch.tensor([0.1, 0.2])  # per-state bounds: the tensor
    assert torch.equal(proj.min_entropy, torch.tensor([0.1, 0.2]).double())
