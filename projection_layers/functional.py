"""Functional forms of every projection and the Gaussian quantities they use.

``import projection_layers.functional as PF``; all functions are plain torch code on tensors with
leading batch dimensions, differentiable (twice) and usable under ``torch.func.vmap``.
"""

from .entropy import entropy_projection, entropy_projection_diag, entropy_shift
from .exact import boundary_mix_with_uniform
from .gaussian import (
    LOG_2PI_E,
    gaussian_entropy,
    gaussian_entropy_diag,
    gaussian_kl,
    gaussian_kl_diag,
    kl_parts,
    kl_parts_diag,
)
from .kl import entropy_kl_inverse, entropy_kl_projection, kl_projection
from .softmax import (
    softmax_entropy,
    softmax_entropy_projection,
    softmax_min_entropy,
    softmax_projected_logits,
)

__all__ = [
    "LOG_2PI_E",
    "boundary_mix_with_uniform",
    "entropy_kl_inverse",
    "entropy_kl_projection",
    "entropy_projection",
    "entropy_projection_diag",
    "entropy_shift",
    "gaussian_entropy",
    "gaussian_entropy_diag",
    "gaussian_kl",
    "gaussian_kl_diag",
    "kl_parts",
    "kl_parts_diag",
    "kl_projection",
    "softmax_entropy",
    "softmax_entropy_projection",
    "softmax_min_entropy",
    "softmax_projected_logits",
]
