"""Masked logits (``-inf``, as action masking produces) in every soft-max projection: a masked
action keeps probability 0, the bound holds over the allowed actions (or raises where it cannot),
no NaN in values or gradients; plus empty batches and bounds that are not finite."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.distributions import Categorical

from projection_layers import BernoulliEntropyProjection, SoftmaxEntropyProjection
from projection_layers import functional as PF

INF = math.inf

# (method, exact, factor sizes or None)
CONFIGS = {
    "mixture": ("mixture", False, None),
    "mixture exact": ("mixture", True, None),
    "tempered": ("tempered", False, None),
    "tempered product": ("tempered", False, (3, 4, 2)),
    "tempered equal product": ("tempered", False, (3, 3)),
}


def _mask(gen, batch, sizes, p_masked):
    """A random mask [batch, sum(sizes)] with at least one allowed action in every factor."""
    parts = []
    for k in sizes:
        allowed = torch.rand(batch, k, generator=gen) >= p_masked
        keep = torch.randint(k, (batch, 1), generator=gen)
        parts.append(allowed.scatter(-1, keep, True))
    return torch.cat(parts, -1)


def _log_allowed(mask, sizes):
    """log of the number of allowed joint outcomes per row."""
    return sum(t.sum(-1).double().log() for t in torch.split(mask, list(sizes), -1))


def _project(name, logits, beta):
    method, exact, sizes = CONFIGS[name]
    return PF.softmax_entropy_projection(logits, beta, exact=exact, method=method, sizes=sizes)


def _sizes(name, n):
    return CONFIGS[name][2] or (n,)


def _tol(dtype, bound):
    return (1e-12 if dtype == torch.float64 else 2e-5) * max(1.0, abs(bound))


@settings(max_examples=120, deadline=None)
@given(
    name=st.sampled_from(list(CONFIGS)),
    n=st.integers(2, 40),
    seed=st.integers(0, 2**31 - 1),
    scale=st.sampled_from([0.1, 1.0, 10.0, 1e4]),
    p_masked=st.floats(0.0, 0.9),
    frac=st.floats(-0.5, 1.0),
    per_row=st.booleans(),
    dtype=st.sampled_from([torch.float32, torch.float64]),
)
def test_masked_actions_keep_probability_zero_and_the_bound_holds_over_the_rest(
    name, n, seed, scale, p_masked, frac, per_row, dtype
):
    sizes = _sizes(name, n)
    gen = torch.Generator().manual_seed(seed)
    mask = _mask(gen, 8, sizes, p_masked)
    raw = torch.randn(8, sum(sizes), generator=gen, dtype=torch.float64) * scale
    logits = torch.where(mask, raw, -INF).to(dtype).requires_grad_(True)
    log_k = _log_allowed(mask, sizes)
    beta = (frac * log_k).to(dtype) if per_row else frac * log_k.min().item()
    log_p = _project(name, logits, beta)
    assert log_p.dtype == dtype
    assert torch.isneginf(log_p[~mask]).all()  # probability exactly 0
    assert torch.isfinite(log_p[mask]).all()
    entropy = PF.softmax_entropy(log_p.double(), sizes)
    bound = torch.as_tensor(beta, dtype=torch.float64)
    assert (entropy >= bound - _tol(dtype, 1.0) * log_k.clamp_min(1.0)).all()
    for part in torch.split(log_p.double().exp(), list(sizes), -1):
        assert ((part.sum(-1) - 1).abs() <= 4 * n * torch.finfo(dtype).eps).all()
    feasible = PF.softmax_entropy(logits.detach().double(), sizes) >= bound
    unprojected = torch.cat(
        [torch.log_softmax(t, -1) for t in torch.split(logits.detach(), list(sizes), -1)], -1
    )
    torch.testing.assert_close(log_p.detach()[feasible], unprojected[feasible])
    # gradients: finite on the allowed logits, exactly 0 on the masked ones
    weights = torch.randn(log_p.shape, generator=gen, dtype=torch.float64).to(dtype)
    factors = torch.split(log_p, list(sizes), -1)
    loss = (log_p.exp() * weights).sum() + sum(
        Categorical(logits=t).entropy().sum() for t in factors
    )
    (grad,) = torch.autograd.grad(loss, logits)
    assert torch.isfinite(grad).all() and (grad[~mask] == 0).all()


@pytest.mark.parametrize("name", list(CONFIGS))
def test_gradcheck_float64_with_masks(name):
    sizes = _sizes(name, 5)
    gen = torch.Generator().manual_seed(3)
    mask = _mask(gen, 4, sizes, 0.4)
    mask[0] = True  # one row without a mask
    free = (torch.randn(4, sum(sizes), generator=gen, dtype=torch.float64) * 3).requires_grad_()
    beta = 0.6 * _log_allowed(mask, sizes)  # active in some rows
    beta[1] = 0.0

    def probs(z, b):
        return _project(name, torch.where(mask, z, -INF), b).exp()

    assert torch.autograd.gradcheck(probs, (free, beta.clone().requires_grad_()))
    assert torch.autograd.gradgradcheck(probs, (free, beta.clone().requires_grad_()))


def test_mixture_mixes_with_the_uniform_distribution_on_the_allowed_actions():
    logits = torch.tensor([[5.0, -INF, 0.0, -1.0, -INF]], dtype=torch.float64)
    beta = 0.9
    r = torch.softmax(logits, -1)
    h = PF.softmax_entropy(logits)
    torch.testing.assert_close(h, -(r[r > 0] * r[r > 0].log()).sum().reshape(1))
    u = torch.tensor([[1.0, 0.0, 1.0, 1.0, 0.0]], dtype=torch.float64) / 3
    alpha = (math.log(3) - beta) / (math.log(3) - h)
    expected = alpha * r + (1 - alpha) * u
    got = PF.softmax_entropy_projection(logits, beta, method="mixture").exp()
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=0)
    exact = PF.softmax_entropy_projection(logits, beta, exact=True, method="mixture")
    assert PF.softmax_entropy(exact).item() == pytest.approx(beta, abs=1e-13)


def test_softmax_entropy_is_over_the_allowed_actions():
    logits = torch.tensor([[-INF, 3.0, 0.0], [1.0, -INF, -INF]], requires_grad=True)
    entropy = PF.softmax_entropy(logits)
    torch.testing.assert_close(
        entropy, torch.stack([Categorical(logits=logits[0, 1:]).entropy(), torch.tensor(0.0)])
    )
    (grad,) = torch.autograd.grad(entropy.sum(), logits)
    assert torch.isfinite(grad).all() and (grad[torch.isneginf(logits)] == 0).all()
    assert PF.softmax_min_entropy(logits) == pytest.approx(0.0)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_a_bound_above_the_log_of_the_allowed_actions_raises(name):
    sizes = _sizes(name, 4)
    logits = torch.zeros(2, sum(sizes))
    logits[1, 1] = -INF  # row 1 loses one category of its first factor
    top = sum(math.log(k) for k in sizes)
    limit = top - math.log(sizes[0]) + math.log(sizes[0] - 1)
    _project(name, logits, limit)  # at the limit: fine
    for beta in (limit + 1e-3, torch.tensor([0.0, limit + 1e-3])):
        with pytest.raises(ValueError, match=r"min_entropy must be <= log\(k\).*row 1"):
            _project(name, logits, beta)
    everything = torch.full((1, sum(sizes)), -INF)
    with pytest.raises(ValueError, match="allowed action"):
        _project(name, everything, 0.0)


def _layers():
    layers = {
        name: SoftmaxEntropyProjection(0.5, exact=exact, method=method, sizes=sizes)
        for name, (method, exact, sizes) in CONFIGS.items()
    }
    layers["bernoulli"] = BernoulliEntropyProjection(0.5)
    return layers


def _width(name):
    return sum(_sizes(name, 3)) if name != "bernoulli" else 3


@pytest.mark.parametrize("name", [*CONFIGS, "bernoulli"])
def test_masked_inputs_under_vmap_match_eager(name):
    layer = _layers()[name]
    gen = torch.Generator().manual_seed(4)
    n = _width(name)
    logits = torch.randn(6, n, generator=gen, dtype=torch.float64) * 4
    logits[torch.rand(6, n, generator=gen) < 0.3] = -INF
    logits[:, 0] = 2.0  # a bit that is not certain
    if name != "bernoulli":  # two allowed actions in every factor, so that 0.3 <= log k
        offset = 0
        for k in _sizes(name, 3):
            logits[:, offset : offset + 2] = torch.tensor([2.0, -1.0], dtype=torch.float64)
            offset += k
    eager = layer(logits, min_entropy=0.3)
    torch.testing.assert_close(torch.func.vmap(lambda x: layer(x, 0.3))(logits), eager)


@pytest.mark.parametrize("name", ["mixture", "mixture exact", "tempered product"])
def test_masked_inputs_compile_with_fullgraph(name):
    layer = _layers()[name]
    gen = torch.Generator().manual_seed(5)
    sizes = _sizes(name, 5)
    mask = _mask(gen, 6, sizes, 0.4)
    logits = torch.where(
        mask, torch.randn(6, sum(sizes), generator=gen, dtype=torch.float64) * 4, -INF
    )
    torch.compiler.reset()
    compiled = torch.compile(layer, fullgraph=True, backend="aot_eager")
    x1 = logits.clone().requires_grad_()
    x2 = logits.clone().requires_grad_()
    want, got = layer(x1), compiled(x2)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)
    (g1,) = torch.autograd.grad((want.exp() * torch.arange(want.shape[-1])).sum(), x1)
    (g2,) = torch.autograd.grad((got.exp() * torch.arange(got.shape[-1])).sum(), x2)
    torch.testing.assert_close(g2, g1, rtol=1e-10, atol=1e-12)
    assert (g2[~mask] == 0).all()


def test_exact_mixture_forward_mode_matches_reverse_mode_with_masks():
    mask = torch.tensor([True, False, True, True, False])
    z = torch.tensor([3.0, 0.0, -1.0, 0.5, 2.0], dtype=torch.float64)

    def probs(x):
        full = torch.where(mask, x, -INF)
        return PF.softmax_entropy_projection(full, 0.9, exact=True, method="mixture").exp()

    torch.testing.assert_close(
        torch.func.jacfwd(probs)(z), torch.autograd.functional.jacobian(probs, z)
    )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_bernoulli_certain_bits_stay_certain(dtype):
    logits = torch.tensor([[INF, 0.3, -2.0], [4.0, 5.0, -INF], [-INF, INF, 6.0]], dtype=dtype)
    logits.requires_grad_(True)
    beta = 0.5
    out = PF.tempered_bernoulli_projection(logits, beta)
    certain = torch.isinf(logits)
    assert torch.equal(out[certain], logits[certain].detach())
    assert torch.isfinite(out[~certain]).all()
    entropy = PF.bernoulli_entropy(out.double())
    assert torch.isfinite(entropy).all() and (entropy >= beta - _tol(dtype, beta)).all()
    # (torch's Bernoulli entropy has NaN gradients at infinite logits itself)
    loss = PF.bernoulli_entropy(out).sum() + torch.sigmoid(out[~certain]).sum()
    (grad,) = torch.autograd.grad(loss, logits)
    assert torch.isfinite(grad).all() and (grad[certain] == 0).all()
    with pytest.raises(ValueError, match=r"min_entropy must be <= log\(k\)"):
        PF.tempered_bernoulli_projection(logits, 2 * math.log(2) + 1e-3)  # one bit left in row 2


@pytest.mark.parametrize("name", [*CONFIGS, "bernoulli"])
def test_empty_batches_give_empty_results(name):
    layer = _layers()[name]
    n = _width(name)
    x = torch.zeros(0, n, requires_grad=True)
    out = layer(x)
    assert out.shape == (0, n)
    out.sum().backward()
    assert x.grad.shape == (0, n)
    projected, weight = layer.projected(x)
    assert projected.shape == (0, n) and weight.shape == (0,)
    assert layer.feasible(out).shape == (0,)


def test_empty_batches_in_the_functional_forms():
    x = torch.zeros(0, 3)
    for method in PF.METHODS:
        assert PF.softmax_entropy_projection(x, 0.5, method=method).shape == (0, 3)
        assert PF.softmax_projected_logits(x, 0.5, method=method).shape == (0, 3)
    assert PF.softmax_entropy_projection(x, 0.5, True, "mixture").shape == (0, 3)
    assert PF.tempered_softmax_projection(x, 0.5).shape == (0, 3)
    assert PF.tempered_temperature(x, 0.5).shape == (0,)
    assert PF.tempered_softmax_projection(torch.zeros(0, 4), 0.5, (2, 2)).shape == (0, 4)
    assert PF.tempered_bernoulli_projection(x, 0.5).shape == (0, 3)
    assert PF.bernoulli_temperature(x, 0.5).shape == (0,)
    assert PF.bernoulli_projected_logits(x, 0.5).shape == (0, 3)


@pytest.mark.parametrize("name", [*CONFIGS, "bernoulli"])
@pytest.mark.parametrize("bound", [math.nan, math.inf, -math.inf, 10.0])
def test_a_bound_per_call_that_is_not_finite_or_too_large_raises(name, bound):
    layer = _layers()[name]
    x = torch.randn(4, _width(name))
    for value in (bound, torch.full((4,), bound)):
        with pytest.raises(ValueError, match=r"min_entropy must be <= log\(n\).*allowed range"):
            layer(x, min_entropy=value)
    with pytest.raises(ValueError, match="min_entropy"):
        layer.projected(x, min_entropy=bound)


@pytest.mark.parametrize("name", [*CONFIGS, "bernoulli"])
def test_nan_logits_give_nan_rows_and_leave_the_others_alone(name):
    layer = _layers()[name]
    x = torch.randn(3, _width(name), dtype=torch.float64) * 5
    clean = layer(x)
    x[1, 0] = math.nan
    out = layer(x)
    assert torch.isnan(out[1]).any()
    torch.testing.assert_close(out[[0, 2]], clean[[0, 2]])


@pytest.mark.parametrize("name", ["mixture", "mixture exact", "tempered"])
def test_sb3_contrib_action_masks_survive_the_projection(name):
    """MaskablePPO's masks (sb3-contrib) as -inf logits before the projection: its masking of
    the projected distribution then changes nothing, and the bound holds over the allowed
    actions."""
    distributions = pytest.importorskip("sb3_contrib.common.maskable.distributions")
    gen = torch.Generator().manual_seed(6)
    masks = _mask(gen, 16, (6,), 0.5)
    logits = torch.randn(16, 6, generator=gen) * 4
    beta = 0.5 * _log_allowed(masks, (6,)).float()
    log_p = _project(name, torch.where(masks, logits, -INF), beta)
    dist = distributions.MaskableCategorical(logits=log_p)
    dist.apply_masking(masks)
    assert (dist.probs[~masks] == 0).all()
    torch.testing.assert_close(dist.probs, log_p.exp())
    assert (dist.entropy() >= beta - _tol(torch.float32, 1.0)).all()
