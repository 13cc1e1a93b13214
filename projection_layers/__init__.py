"""projection-layers: differentiable constraint-space projections for PyTorch.

A projection g maps unconstrained parameters to a distribution that satisfies a constraint (a KL
trust region, an entropy bound), so that a constrained maximisation of f becomes the unconstrained
maximisation of f∘g by plain autograd. This implements R. Akrour, J. Peters and G. Neumann,
*Constraint-Space Projection Direct Policy Search*. torch is the only dependency.
"""

from . import functional
from .modules import (
    BernoulliEntropyProjection,
    GaussianEntropyKLProjection,
    GaussianEntropyProjection,
    GaussianKLProjection,
    SoftmaxEntropyProjection,
)
from .softmax_kl import SoftmaxEntropyKLProjection
from .validation import set_validate_args

__version__ = "0.1.0"

__all__ = [
    "BernoulliEntropyProjection",
    "GaussianEntropyKLProjection",
    "GaussianEntropyProjection",
    "GaussianKLProjection",
    "SoftmaxEntropyKLProjection",
    "SoftmaxEntropyProjection",
    "functional",
    "set_validate_args",
]
