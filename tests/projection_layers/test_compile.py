"""Every layer compiles with ``torch.compile(fullgraph=True)``, forward and backward, and gives
the eager values and gradients."""

import math
import shutil

import pytest
import torch

from projection_layers import (
    BernoulliEntropyProjection,
    GaussianEntropyKLProjection,
    GaussianEntropyProjection,
    GaussianKLProjection,
    SoftmaxEntropyProjection,
)


def _gaussian_inputs(full, d=3, batch=6):
    gen = torch.Generator().manual_seed(0)
    mean = torch.randn(batch, d, generator=gen, dtype=torch.float64)
    if full:
        param = torch.randn(batch, d, d, generator=gen, dtype=torch.float64)
        q_scale = torch.eye(d, dtype=torch.float64).expand(batch, d, d) * 0.7
    else:
        param = torch.randn(batch, d, generator=gen, dtype=torch.float64)
        q_scale = torch.full((batch, d), 0.7, dtype=torch.float64)
    return mean, param, torch.zeros(batch, d, dtype=torch.float64), q_scale


def _logits():
    gen = torch.Generator().manual_seed(1)
    return (torch.randn(8, 5, generator=gen, dtype=torch.float64) * 4,)


LAYERS = {
    "entropy diag": (GaussianEntropyProjection(1.5), lambda: (_gaussian_inputs(False)[1],)),
    "entropy full": (
        GaussianEntropyProjection(1.5, diagonal=False),
        lambda: (_gaussian_inputs(True)[1],),
    ),
    "entropy equality": (GaussianEntropyProjection(1.5, equality=True), lambda: (_logits()[0],)),
    "softmax": (SoftmaxEntropyProjection(0.5 * math.log(5), method="mixture"), _logits),
    "softmax exact": (
        SoftmaxEntropyProjection(0.5 * math.log(5), exact=True, method="mixture"),
        _logits,
    ),
    "softmax tempered": (SoftmaxEntropyProjection(0.5 * math.log(5), method="tempered"), _logits),
    "softmax tempered product": (
        SoftmaxEntropyProjection(1.0, method="tempered", sizes=(2, 3)),
        _logits,
    ),
    "bernoulli": (BernoulliEntropyProjection(1.5), _logits),
}
for _full in (False, True):
    for _exact in (False, True):
        _name = f"{'full' if _full else 'diag'}{' exact' if _exact else ''}"
        LAYERS[f"entropy+KL {_name}"] = (
            GaussianEntropyKLProjection(0.1, 0.05, exact=_exact),
            lambda full=_full: _gaussian_inputs(full),
        )
        LAYERS[f"KL {_name}"] = (
            GaussianKLProjection(0.1, exact=_exact),
            lambda full=_full: _gaussian_inputs(full),
        )


def _values_and_grads(fn, inputs):
    leaves = [t.clone().requires_grad_(i < 2) for i, t in enumerate(inputs)]
    outs = fn(*leaves)
    outs = outs if isinstance(outs, tuple) else (outs,)
    gen = torch.Generator().manual_seed(2)
    loss = sum((o * torch.randn(o.shape, generator=gen, dtype=o.dtype)).sum() for o in outs)
    grads = torch.autograd.grad(loss, [t for t in leaves if t.requires_grad])
    return [o.detach() for o in outs], list(grads)


@pytest.mark.parametrize("name", list(LAYERS))
def test_layer_compiles_with_fullgraph_and_matches_eager(name):
    layer, make = LAYERS[name]
    inputs = make()
    torch.compiler.reset()
    compiled = torch.compile(layer, fullgraph=True, backend="aot_eager")
    want_out, want_grad = _values_and_grads(layer, inputs)
    got_out, got_grad = _values_and_grads(compiled, inputs)
    for got, want in zip(got_out + got_grad, want_out + want_grad, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)


def test_the_bound_is_a_graph_input_not_a_constant():
    layer = SoftmaxEntropyProjection(0.2, method="mixture")
    compiled = torch.compile(layer, fullgraph=True, backend="aot_eager")
    (logits,) = _logits()
    compiled(logits)
    layer.min_entropy = 1.2  # the schedule changes the bound every iteration
    out = compiled(logits)
    torch.testing.assert_close(out, layer(logits))


@pytest.mark.skipif(shutil.which("c++") is None, reason="inductor needs a C++ compiler on CPU")
@pytest.mark.parametrize("name", ["softmax", "entropy+KL diag"])
def test_inductor_fuses_the_hot_layers(name):
    layer, make = LAYERS[name]
    inputs = make()
    torch.compiler.reset()
    compiled = torch.compile(layer, fullgraph=True)
    want_out, want_grad = _values_and_grads(layer, inputs)
    got_out, got_grad = _values_and_grads(compiled, inputs)
    for got, want in zip(got_out + got_grad, want_out + want_grad, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-11)
