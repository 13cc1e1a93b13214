"""Returns of the kinds the search property tests draw, for parameters ``theta [..., K, d]``."""

import torch

f64 = torch.float64


def sample_returns(kind: str, theta: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """``quadratic`` (a random concave quadratic plus a linear term), ``linear``,
    ``large_linear`` (the same times 1e3), ``noise`` (Gaussian, independent of theta), ``heavy``
    (log-normal, heavy-tailed), ``bumpy`` (sines on a quadratic), ``ties`` (0 or 1)."""
    d = theta.shape[-1]
    if kind == "quadratic":
        a = torch.randn(d, d, generator=gen, dtype=f64)
        return -(theta @ (a @ a.T) * theta).sum(-1) + theta.sum(-1)
    if kind in ("linear", "large_linear"):
        scale = 1e3 if kind == "large_linear" else 1.0
        return scale * theta @ torch.randn(d, generator=gen, dtype=f64)
    if kind == "noise":
        return torch.randn(theta.shape[:-1], generator=gen, dtype=f64)
    if kind == "heavy":
        return torch.exp(4 * torch.randn(theta.shape[:-1], generator=gen, dtype=f64))
    if kind == "bumpy":
        return torch.sin(3 * theta).sum(-1) + 0.1 * theta.square().sum(-1)
    if kind == "ties":
        return torch.randint(0, 2, theta.shape[:-1], generator=gen).to(f64)
    raise ValueError(f"unknown kind {kind!r}")
