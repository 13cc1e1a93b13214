r"""CMA-ES (pycma's ``cma.CMAEvolutionStrategy``) behind the ask/tell of the search algorithms.

The CMA-ES baseline of the search-cost benchmark and of the BBOB and linear-policy studies. It
maximizes (pycma minimizes; the returns are negated), asks for exactly ``popsize`` samples per
iteration, and exposes the search distribution $\mathcal N(m, \sigma^2C)$ as ``mean`` and
``cov``, so that its KL between successive distributions can be measured like ours. pycma's own
stopping rules are switched off (``tolx = 0`` and friends), so a run lasts the budget that the
caller gives it.
"""

from __future__ import annotations

import numpy as np
import torch

from experiments.extras import require


class CMAES:
    """CMA-ES with population size ``popsize`` from ``N(mean, sigma^2 I)``.

    Args:
        mean: initial mean ``[d]`` (array-like).
        sigma: initial step size, ``(0, inf)``.
        popsize: samples per iteration, ``>= 2``.
        seed: pycma's seed (``>= 0``; pycma treats 0 as "random", so ``seed + 1`` is passed).

    Raises:
        ValueError: on a non-positive sigma or a popsize below 2.
        ModuleNotFoundError: if pycma is not installed (the ``bbob`` or ``peers`` extra).
    """

    def __init__(self, mean: np.ndarray, sigma: float, popsize: int, seed: int) -> None:
        require("cma", "CMA-ES (experiments.tools.cma_es)")
        import cma

        if not sigma > 0:
            raise ValueError(f"sigma must be in (0, inf), got {sigma}")
        if popsize < 2:
            raise ValueError(f"popsize must be >= 2, got {popsize}")
        opts = {
            "popsize": int(popsize),
            "seed": int(seed) + 1,
            "verbose": -9,
            "tolx": 0,
            "tolfun": 0,
            "tolfunhist": 0,
            "tolstagnation": int(1e9),
            "tolflatfitness": int(1e9),
            "tolconditioncov": np.inf,
            "CMA_diagonal": False,
        }
        self.popsize = int(popsize)
        self.es = cma.CMAEvolutionStrategy(np.asarray(mean, dtype=float), float(sigma), opts)

    def ask(self, k: int | None = None) -> np.ndarray:
        """The next population ``[popsize, d]`` (``k``, if given, must equal ``popsize``)."""
        if k is not None and k != self.popsize:
            raise ValueError(f"k must equal popsize = {self.popsize}, got {k}")
        self._xs = self.es.ask()
        return np.asarray(self._xs)

    def tell(self, theta: np.ndarray, returns: np.ndarray) -> None:
        """Update from the returns ``[popsize]`` (higher is better) of the last `ask()`."""
        self.es.tell(self._xs, (-np.asarray(returns, dtype=float)).tolist())

    @property
    def mean(self) -> torch.Tensor:
        """The current mean ``[d]`` (float64)."""
        return torch.tensor(self.es.mean, dtype=torch.float64)

    @property
    def cov(self) -> torch.Tensor:
        r"""The current covariance $\sigma^2C$ ``[d, d]`` (float64)."""
        return torch.tensor(self.es.sigma**2 * np.asarray(self.es.sm.C, dtype=float))

    def dist(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, cov)``."""
        return self.mean, self.cov
