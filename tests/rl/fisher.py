"""A test helper: TRPO's Fisher-vector product through a projected distribution."""

import torch
from stable_baselines3.common.distributions import kl_divergence


def assert_fisher_vector_product_finite(new, old, params) -> None:
    """Differentiates ``KL(old || new)`` twice, as TRPO's conjugate gradient does, and checks that
    the Hessian-vector product is finite and not zero."""
    kl = kl_divergence(new, old).mean()
    assert kl.item() > 0
    grads = torch.autograd.grad(kl, params, create_graph=True, allow_unused=True)
    used = [(g, p) for g, p in zip(grads, params, strict=True) if g is not None]
    flat = torch.cat([g.reshape(-1) for g, _ in used])
    v = torch.randn_like(flat)
    hvp = torch.autograd.grad((flat * v).sum(), [p for _, p in used], allow_unused=True)
    hvp_flat = torch.cat([h.reshape(-1) for h in hvp if h is not None])
    assert torch.isfinite(hvp_flat).all() and hvp_flat.abs().sum() > 0
