"""The direct-search methods the BBOB and linear-policy studies compare, built in one place.

* ``ProjectionPS``: [`ProjectionPS`][rl.search.ProjectionPS] with KL <= eps and the entropy-loss
  bound beta (Eqs. 2-4);
* ``ProjectionPS-CSA``: the same with ``step_size="csa"``, the entropy set by cumulative
  step-size adaptation inside the KL bound, and the cheaper inner solve (`PROJECTION_PS_CSA`);
* ``MORE``: [`MORE`][rl.search.MORE] with the same bounds and a ridge penalty;
* ``CAS-MORE``: MORE with ``step_size="csa"`` (Hüttenrauch and Neumann, JMLR 2024, with the
  entropy rule enforced inside the KL bound), with its own KL bound `CAS_MORE_EPS`;
* ``REPS``: [`REPS`][rl.search.REPS] with the KL bound alone;
* ``CMA-ES``: [`CMAES`][experiments.tools.cma_es.CMAES], with neither bound.
"""

from __future__ import annotations

from typing import Any

import torch

SEARCHERS: tuple[str, ...] = (
    "ProjectionPS",
    "ProjectionPS-CSA",
    "MORE",
    "CAS-MORE",
    "REPS",
    "CMA-ES",
)
"""Every searcher `make_searcher()` builds."""

CAS_MORE_EPS: float = 0.5
"""The KL bound of ``CAS-MORE`` in the studies: CAS-MORE's own bound on its mean step (its
``epsilon_mean``). On the generated quadratics of ``experiments.benchmarks.step_size`` (seeds
200-202, d = 10) 0.5 beat 0.1: log10 of the final gap (far sphere, far ellipsoid,
ill-conditioned near) +1.62 / +3.29 / -1.72 against +2.11 / +3.96 / -1.35; 1.0 was worse near
the optimum (-0.99). ProjectionPS-CSA keeps the study's bound: at 0.5 it was better on the
quadratics (+1.50 / +3.70 / -1.00) but diverged in the full BBOB run (f18 at d = 5; with rank
utilities, another problem at d = 10), its mean and standard deviations growing until the
returns overflowed."""

PROJECTION_PS_CSA: dict[str, Any] = {"step_size": "csa", "start": "gradient", "steps": 25}
"""``ProjectionPS-CSA``'s options: chosen with ``experiments.benchmarks.step_size`` on generated
quadratics (seeds 200-202, d = 10, K = 10, 80 updates, KL <= 0.1), where the gradient start
with 25 steps matched or beat 100 steps from q on all three families at about a third of the
time. The CSA constants keep the defaults of
[`CumulativeStepSize`][rl.search.base.CumulativeStepSize] (the direction normalisation, a gain
of 2, a larger KL share and rank utilities each traded one family for another or lost)."""


def make_searcher(
    algo: str,
    mean: torch.Tensor,
    cov: torch.Tensor,
    *,
    eps: float,
    beta: float,
    more_ridge: float,
    sigma0: float,
    population: int,
    seed: int,
    cas_more_eps: float = CAS_MORE_EPS,
) -> Any:
    """One searcher of `SEARCHERS` from ``N(mean, cov)``.

    Args:
        algo: its name.
        mean: ``[d]`` or ``[B, d]`` (``CMA-ES``: ``[d]`` only).
        cov: ``[d, d]`` or ``[B, d, d]`` (``CMA-ES`` starts from ``sigma0`` instead).
        eps: the KL bound of ProjectionPS, ProjectionPS-CSA, MORE and REPS.
        beta: the entropy-loss bound of ProjectionPS and MORE (unused by their ``-CSA``
            variants, whose entropy rule replaces it).
        more_ridge: MORE's ridge penalty.
        sigma0: CMA-ES's initial step size.
        population: CMA-ES's population (the others take K at each ``ask``).
        seed: the sampler's seed.
        cas_more_eps: the KL bound of CAS-MORE.

    Returns:
        The searcher (ask/tell).

    Raises:
        ValueError: for a name not in `SEARCHERS`.
    """
    from experiments.tools.cma_es import CMAES
    from rl.search import MORE, REPS, ProjectionPS

    if algo == "CMA-ES":
        return CMAES(mean.numpy(), sigma0, population, seed)
    if algo == "ProjectionPS":
        return ProjectionPS(mean, cov, eps=eps, beta=beta, seed=seed)
    if algo == "ProjectionPS-CSA":
        return ProjectionPS(mean, cov, eps=eps, beta=beta, seed=seed, **PROJECTION_PS_CSA)
    if algo == "MORE":
        return MORE(mean, cov, eps=eps, beta=beta, ridge=more_ridge, seed=seed)
    if algo == "CAS-MORE":
        return MORE(
            mean, cov, eps=cas_more_eps, beta=beta, ridge=more_ridge, seed=seed, step_size="csa"
        )
    if algo == "REPS":
        return REPS(mean, cov, eps=eps, seed=seed)
    raise ValueError(f"algo must be one of {list(SEARCHERS)}, got {algo!r}")
