"""The ``feasible`` checks beside each projection: true for every projected output, false for
inputs that violate the bound, with a slack of the dtype's rounding only."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from projection_layers import (
    GaussianEntropyKLProjection,
    GaussianEntropyProjection,
    GaussianKLProjection,
    SoftmaxEntropyProjection,
)
from projection_layers import functional as PF

dtypes = st.sampled_from([torch.float32, torch.float64])


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    d=st.integers(1, 8),
    full=st.booleans(),
    exact=st.booleans(),
    scale=st.sampled_from([0.1, 1.0, 3.0]),
    dtype=dtypes,
)
def test_projected_gaussians_are_feasible_and_raw_ones_mostly_not(
    seed, d, full, exact, scale, dtype
):
    gen = torch.Generator().manual_seed(seed)
    batch = 16
    mean = torch.randn(batch, d, generator=gen, dtype=dtype) * scale
    if full:
        param = torch.randn(batch, d, d, generator=gen, dtype=dtype) * scale
        q_scale = torch.eye(d, dtype=dtype).expand(batch, d, d)
        raw = torch.tril(param, -1) + torch.diag_embed(torch.diagonal(param, 0, -2, -1).exp())
    else:
        param = torch.randn(batch, d, generator=gen, dtype=dtype) * scale
        q_scale = torch.ones(batch, d, dtype=dtype)
        raw = param.exp()
    q_mean = torch.zeros(batch, d, dtype=dtype)
    for layer in (GaussianEntropyKLProjection(0.1, 0.05, exact), GaussianKLProjection(0.1, exact)):
        out_mean, out_scale = layer(mean, param, q_mean, q_scale)
        assert layer.feasible(out_mean, out_scale, q_mean, q_scale).all()
        # the raw parameters violate the KL bound wherever their KL exceeds eps by more than the
        # default slack (sqrt of the dtype's eps), and feasible says so
        if full:
            kl = PF.gaussian_kl(mean, raw, q_mean, q_scale)
        else:
            kl = PF.gaussian_kl_diag(mean, raw, q_mean, q_scale)
        violated = kl > 0.1 + 1.01 * math.sqrt(torch.finfo(dtype).eps)
        assert not layer.feasible(mean, raw, q_mean, q_scale)[violated].any()


def test_entropy_feasible_checks_the_bound_and_equality():
    proj = GaussianEntropyProjection(0.5)
    lam = torch.tensor([[-3.0, -3.0], [2.0, 2.0]], dtype=torch.float64)
    std = proj(lam)
    assert proj.feasible(std).all()
    assert proj.feasible(lam.exp()).tolist() == [False, True]
    eq = GaussianEntropyProjection(0.5, equality=True)
    assert eq.feasible(eq(lam)).all()
    assert eq.feasible(lam.exp()).tolist() == [False, False]
    full = GaussianEntropyProjection(0.5, diagonal=False)
    tril_param = torch.diag_embed(lam)
    assert full.feasible(full(tril_param)).all()
    assert full.feasible(torch.diag_embed(lam.exp())).tolist() == [False, True]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("exact", [False, True])
def test_softmax_feasible_on_extreme_logits(dtype, exact):
    logits = torch.tensor([[1e4, -1e4, 0.0], [0.0, 0.0, 0.0], [3.0, 0.0, -1.0]], dtype=dtype)
    proj = SoftmaxEntropyProjection(0.9 * math.log(3), exact=exact, method="mixture")
    assert proj.feasible(proj(logits)).all()
    assert proj.feasible(logits).tolist() == [False, True, False]


def test_feasible_slack_is_rounding_and_atol_is_checked():
    proj = SoftmaxEntropyProjection(math.log(2))
    uniform = torch.zeros(1, 2, dtype=torch.float64)
    assert proj.feasible(uniform).all()
    just_below = torch.tensor([[1e-3, 0.0]], dtype=torch.float64)  # H = log 2 - 1.25e-7
    assert proj.feasible(just_below).tolist() == [False]
    assert proj.feasible(just_below, atol=1e-6).tolist() == [True]
    with pytest.raises(ValueError, match="atol must be >= 0"):
        proj.feasible(uniform, atol=-1.0)
