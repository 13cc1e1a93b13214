"""Functional forms of every projection, their feasibility checks, and the Gaussian and soft-max
quantities they use.

``import projection_layers.functional as PF``; all functions are plain torch code on tensors with
leading batch dimensions, differentiable (twice), usable under ``torch.func.vmap`` and
``torch.compile(fullgraph=True)``.
"""

from .entropy import (
    entropy_feasible,
    entropy_loss_shift,
    entropy_projection,
    entropy_projection_diag,
    entropy_shift,
)
from .gaussian import (
    LOG_2PI,
    LOG_2PI_E,
    gaussian_entropy,
    gaussian_entropy_diag,
    gaussian_entropy_log_std,
    gaussian_kl,
    gaussian_kl_diag,
    gaussian_log_prob,
    kl_parts,
    kl_parts_diag,
    kl_parts_log_std,
)
from .kl import (
    entropy_band_kl_projection,
    entropy_change_limits,
    entropy_kl_inverse,
    entropy_kl_projection,
    kl_feasible,
    kl_projection,
    kl_step_diag,
    scale_kl,
)
from .softmax import (
    DEFAULT_METHOD,
    METHODS,
    SoftmaxMethod,
    softmax_entropy,
    softmax_entropy_feasible,
    softmax_entropy_projection,
    softmax_method,
    softmax_min_entropy,
    softmax_projected_logits,
)
from .softmax_kl import softmax_entropy_kl_feasible, softmax_entropy_kl_projection
from .tempered import (
    bernoulli_entropy,
    bernoulli_projected_logits,
    bernoulli_temperature,
    tempered_bernoulli_projection,
    tempered_softmax_projection,
    tempered_temperature,
)

__all__ = [
    "DEFAULT_METHOD",
    "LOG_2PI",
    "METHODS",
    "SoftmaxMethod",
    "bernoulli_entropy",
    "bernoulli_projected_logits",
    "bernoulli_temperature",
    "LOG_2PI_E",
    "entropy_band_kl_projection",
    "entropy_change_limits",
    "entropy_feasible",
    "entropy_kl_inverse",
    "entropy_kl_projection",
    "entropy_loss_shift",
    "entropy_projection",
    "entropy_projection_diag",
    "entropy_shift",
    "gaussian_entropy",
    "gaussian_entropy_diag",
    "gaussian_entropy_log_std",
    "gaussian_kl",
    "gaussian_kl_diag",
    "gaussian_log_prob",
    "kl_feasible",
    "kl_parts",
    "kl_parts_diag",
    "kl_parts_log_std",
    "kl_projection",
    "kl_step_diag",
    "scale_kl",
    "softmax_entropy",
    "softmax_entropy_feasible",
    "softmax_entropy_kl_feasible",
    "softmax_entropy_kl_projection",
    "softmax_entropy_projection",
    "softmax_method",
    "softmax_min_entropy",
    "softmax_projected_logits",
    "tempered_bernoulli_projection",
    "tempered_softmax_projection",
    "tempered_temperature",
]
