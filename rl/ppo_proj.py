r"""PPO with a trust region in every state: ``PPOProj``.

The policy acts as [`PPOInq`][rl.algos.PPOInq]'s does: the network's output through the entropy
layer, so $\mathcal H(\pi(\cdot|s)) \ge \beta_t$ holds exactly in every state (Eq. 7), with the
same linear schedule of $\beta_t$. The update differs from PPO's in three places:

1. **Projection.** In every minibatch the new per-state distribution $\pi_\theta(\cdot|s)$ is
   projected onto $\mathrm{KL}(\tilde\pi(\cdot|s)\|q(\cdot|s)) \le \epsilon$ and
   $\mathcal H(\tilde\pi(\cdot|s)) \ge \beta_t$, where q is the rollout policy (its per-state
   parameters are computed once per iteration on the whole buffer, detached): the paper's
   closed-form projection of Sec. 3 for Gaussians, its categorical counterpart for soft-max and
   Bernoulli factors (see [`trust_region`][rl.trust_region]). The surrogate is PPO's on the
   projected policy, $\hat{\mathbb E}[A\,\tilde\pi(a|s)/q(a|s)]$, unclipped by default.
2. **Regression** (TRPL's loss): ``trust_region_coeff`` $\times\,\hat{\mathbb
   E}_s[\mathrm{KL}(\pi_\theta(\cdot|s)\|\operatorname{sg}[\tilde\pi(\cdot|s)])]$ pulls the
   network's own output, the policy that acts, toward the trust region.
3. **Line search.** After the epochs, the policy parameters are moved back toward the rollout
   policy's, $\theta_{old} + \alpha(\theta - \theta_{old})$ with $\alpha = 1, \frac12,
   \frac14, \dots$ (0 after ``max_backtracks`` halvings), until
   $\max_s \mathrm{KL}(\pi_\theta(\cdot|s)\|q(\cdot|s)) \le \epsilon$ over all the rollout's
   states, for the acting policy with the bound of the update, and also with the schedule's next
   bound (the policy that acts in the next rollout: near the largest entropy, one step of the
   schedule alone can move a soft-max policy by most of $\epsilon$); where the schedule's step
   alone moves the rollout policy by more than $\epsilon$, the update may not add to it (the
   largest KL with the next bound stays at most that of the schedule alone, ``kl_max_schedule``).
   The acting policy after the update is
   then within the trust region on every state it was trained on, exactly (to float rounding:
   the test is in float64 on the float32 parameters). Value-function parameters are not moved
   back (see `PPOProj`).

Metrics (SB3's logger, hence TensorBoard, as ``trust_region/<key>``; and `trust_region_history`):

| key | meaning |
|---|---|
| ``kl_bound`` | $\epsilon$ of the update |
| ``kl_max``, ``kl_mean`` | acting policy after the update vs the rollout policy (1) |
| ``kl_next_max``, ``kl_next_p99``, ``kl_next_mean`` | acting policy vs the last one (2) |
| ``kl_projected_max``, ``..._mean`` | the last network's projection vs the rollout policy (1) |
| ``active_fraction`` | share of the minibatch states where the KL projection was active |
| ``entropy``, ``entropy_min`` | acting policy's entropy after the update (1) |
| ``min_entropy`` | the bound $\beta_t$ of the update |
| ``entropy_projected_min`` | smallest entropy of the projected policy (1) |
| ``line_search_step``, ``line_search_backtracks`` | the $\alpha$ kept, and the halvings |
| ``kl_max_next_bound`` | ``kl_max`` for the acting policy with the schedule's next bound (1) |
| ``kl_max_schedule`` | the same for the rollout policy's network: the schedule's step alone (1) |
| ``regression_loss`` | mean of the regression term over the minibatches |

All per-state KLs are $\mathrm{KL}(\pi_{new}(\cdot|s)\|\pi_{old}(\cdot|s))$ of the whole action
distribution. (1) over the states of the rollout the update was trained on. (2) the policy that
collected this rollout against the one that collected the last, on this rollout's states, which
the last update did not see: what a user of the trust region observes (measured by
[`EntropyMetricsCallback`][rl.callbacks.EntropyMetricsCallback] as for any algorithm, and also
logged as ``policy/kl_next_*``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.utils import explained_variance
from torch.nn import functional as F

from rl.algos import PPOInq
from rl.callbacks import DRIFT_KEYS
from rl.distributions import ProjectedDiagGaussianDistribution
from rl.policies import ProjectedPolicyMixin
from rl.trust_region import (
    GaussianFamily,
    Params,
    TrustRegionFamily,
    detach_params,
    family_of,
    index_params,
)

__all__ = ["PPOProj", "TrustRegionUpdate"]


@dataclass
class TrustRegionUpdate:
    """The distributions of the last update on every state of its rollout (detached tensors;
    parameter tuples as [`trust_region`][rl.trust_region] defines them).

    Attributes:
        observations: the rollout's observations, in the order of the parameter rows.
        rollout: the rollout policy q (the acting policy that collected the rollout).
        projected: the last network's projection onto the trust region (the policy of the
            surrogate, before the line search).
        acting: the acting policy after the update (after the line search).
        kl_bound: $\\epsilon$.
        min_entropy: $\\beta_t$ of the update.
        step: the line search's $\\alpha$.
    """

    observations: Any
    rollout: Params
    projected: Params
    acting: Params
    kl_bound: float
    min_entropy: float
    step: float


def _rows(obs: Any, index: th.Tensor | slice) -> Any:
    """Rows ``index`` of observations (a tensor, or a dict of tensors)."""
    return {k: v[index] for k, v in obs.items()} if isinstance(obs, dict) else obs[index]


def _floats(values: list[Any]) -> list[float]:
    """Python floats of scalar tensors (or floats), with one host sync for all of them."""
    if values and isinstance(values[0], th.Tensor):
        return th.stack(values).tolist()
    return [float(v) for v in values]


def _projected_terms(
    family: TrustRegionFamily,
    raw: Params,
    q: Params,
    actions: th.Tensor,
    eps: th.Tensor,
    min_entropy: float,
    exact: bool,
) -> tuple[Params, th.Tensor, th.Tensor, th.Tensor]:
    """A minibatch's projection onto the trust region around ``q`` (rows of the family's
    ``prepare``), the regression term, and the projected policy's log-probabilities of
    ``actions`` and entropies: ``(proj, reg, log_prob, entropy)``."""
    proj = family.project_prepared(raw, q, eps, min_entropy, exact)
    reg = family.kl(raw, detach_params(proj)).mean()
    return proj, reg, family.log_prob(proj, actions), family.entropy(proj)


def _check_kl_bound(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(
            f"kl_bound must be a finite float > 0 (allowed range (0, inf)), got {value!r}"
        )
    if not value > 0:
        raise ValueError(f"kl_bound must be > 0 (allowed range (0, inf)), got {value}")
    return float(value)


class PPOProj(PPOInq):
    r"""PPO whose update goes through a per-state trust-region projection (see the module).

    A drop-in for SB3's ``PPO`` as [`PPOInq`][rl.algos.PPOInq] is (the same policy aliases, any
    ``ActorCriticPolicy`` subclass, the entropy schedule, ``save``/``load``, TensorBoard), with
    ``tb_log_name`` ``"PPOProj"``.

    **What the line search moves.** The policy parameters are those on which the action
    distribution depends, found once by autograd (a parameter is one if the distribution's
    parameters have a gradient path to it): the actor network, ``log_std`` (gSDE's too), the
    action head, and a features extractor shared with the critic. The others (``value_net``,
    the critic's MLP, a separate critic extractor) keep their trained values. With a shared
    extractor (e.g. ``CnnPolicy``'s default ``share_features_extractor=True``) the extractor is
    moved back with the actor, since the trust region is on the distribution it feeds, and the
    value function then changes with it; ``MlpPolicy`` shares no parameters.

    Args:
        policy: ``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"`` or any
            ``ActorCriticPolicy`` subclass (as for ``PPOInq``).
        env: the environment (``Box``, ``Discrete``, ``MultiDiscrete`` or ``MultiBinary``
            actions) or its id.
        *args: positional arguments of ``PPO``.
        kl_bound: $\epsilon$, the per-state bound on $\mathrm{KL}(\pi_{new}\|\pi_{old})$ (nats,
            the whole action distribution); a float > 0 or a schedule of the remaining progress
            (1 to 0), as SB3's ``learning_rate``.
        trust_region_coeff: weight of the regression term (TRPL's ``trust_region_coeff``),
            >= 0.
        exact: land on $\mathrm{KL} = \epsilon$ wherever the projection is active (the closed
            form of Sec. 3 can land inside).
        max_backtracks: halvings of the line search before it returns to the rollout policy
            ($\alpha = 0$), >= 0.
        compile_projection: run the projection of each minibatch, with the regression term and
            the projected log-probabilities, through ``torch.compile`` (one fused kernel for its
            ~100 small operations, forward and backward); ``Box`` actions only. It pays on long
            runs: the first minibatch compiles (seconds to tens of seconds on a CPU; cached on
            disk by inductor), after which the projection costs a fraction of its eager time
            (see the SB3 page). Values and gradients agree with eager mode to rounding.
        **kwargs: keyword arguments of ``PPO`` and ``PPOInq`` (``entropy_start``,
            ``entropy_end``, ``entropy_end_iteration``). ``clip_range`` defaults to ``None``
            (no clipping: the projection bounds the step); a float or schedule turns PPO's
            clipping on, on the projected policy's ratio.

    Raises:
        ValueError: as ``PPOInq``, and for ``kl_bound``, ``trust_region_coeff`` or
            ``max_backtracks`` out of range.
    """

    def __init__(
        self,
        policy: str | type[ActorCriticPolicy],
        env: Any,
        *args: Any,
        kl_bound: float | Callable[[float], float] = 0.03,
        trust_region_coeff: float = 10.0,
        exact: bool = False,
        max_backtracks: int = 10,
        compile_projection: bool = False,
        **kwargs: Any,
    ) -> None:
        if not callable(kl_bound):
            kl_bound = _check_kl_bound(kl_bound)
        if not (isinstance(trust_region_coeff, int | float) and trust_region_coeff >= 0):
            raise ValueError(
                f"trust_region_coeff must be a float >= 0 (allowed range [0, inf)), got "
                f"{trust_region_coeff!r}"
            )
        if isinstance(max_backtracks, bool) or not isinstance(max_backtracks, int):
            raise ValueError(f"max_backtracks must be an int >= 0, got {max_backtracks!r}")
        if max_backtracks < 0:
            raise ValueError(f"max_backtracks must be an int >= 0, got {max_backtracks}")
        self.kl_bound = kl_bound
        self.trust_region_coeff = float(trust_region_coeff)
        self.exact = bool(exact)
        self.max_backtracks = max_backtracks
        self.compile_projection = bool(compile_projection)
        self.trust_region_history: list[dict[str, float]] = []
        self.last_update: TrustRegionUpdate | None = None
        self._actor_names: list[str] | None = None
        if len(args) < 7:  # clip_range is PPO's 7th positional argument after env
            kwargs.setdefault("clip_range", None)
        super().__init__(policy, env, *args, **kwargs)

    def _setup_model(self) -> None:
        clip = self.clip_range
        if clip is None:  # PPO turns clip_range into a schedule; None means no clipping here
            self.clip_range = 0.0
        try:
            super()._setup_model()
        finally:
            if clip is None:
                self.clip_range = None
        self._family = family_of(self.policy.action_dist)
        self._terms = _projected_terms
        if self.compile_projection:
            if not isinstance(self._family, GaussianFamily):
                raise ValueError(
                    "compile_projection=True needs Box actions (a Gaussian policy), got "
                    f"{type(self.action_space).__name__}: the categorical projection depends on "
                    "the entropy bound, which changes every iteration, and would recompile each "
                    "time"
                )
            self._terms = th.compile(_projected_terms, dynamic=False)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "last_update", "_family", "_terms"]

    def learn(  # type: ignore[override]
        self,
        total_timesteps: int,
        callback: Any = None,
        log_interval: int = 1,
        tb_log_name: str = "PPOProj",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> PPOProj:
        """SB3's ``learn`` with the entropy schedule callback in front of ``callback``."""
        return super().learn(
            total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def current_kl_bound(self) -> float:
        r"""$\epsilon$ at the current progress (``kl_bound`` itself, or its schedule's value)."""
        if callable(self.kl_bound):
            return _check_kl_bound(float(self.kl_bound(self._current_progress_remaining)))
        return float(self.kl_bound)

    # --- the parameters the line search moves ------------------------------------------------

    def _actor_parameters(self, obs: Any) -> list[th.nn.Parameter]:
        """The parameters with a gradient path to the action distribution (cached by name)."""
        named = dict(self.policy.named_parameters())
        if self._actor_names is None:
            sample = {k: v[:2] for k, v in obs.items()} if isinstance(obs, dict) else obs[:2]
            trainable = [(n, p) for n, p in named.items() if p.requires_grad]
            with th.enable_grad():
                params = self._family.params(self.policy.get_distribution(sample))
                total = sum(p.sum() for p in params)
                grads = th.autograd.grad(total, [p for _, p in trainable], allow_unused=True)
            self._actor_names = [
                n for (n, _), g in zip(trainable, grads, strict=True) if g is not None
            ]
        return [named[n] for n in self._actor_names]

    def _evaluate(self, obs: Any, actions: th.Tensor) -> tuple[th.Tensor, Params]:
        """Values and acting-distribution parameters of a minibatch, with their graph."""
        policy = self.policy
        if type(policy).evaluate_actions is not ActorCriticPolicy.evaluate_actions:
            # a policy with its own evaluate_actions: its distribution is the last one built
            values, _, _ = policy.evaluate_actions(obs, actions)
            return values, self._family.params(policy.action_dist)
        # SB3's evaluate_actions without its log_prob and entropy, which the projection replaces
        features = policy.extract_features(obs)
        if policy.share_features_extractor:
            latent_pi, latent_vf = policy.mlp_extractor(features)
        else:
            latent_pi = policy.mlp_extractor.forward_actor(features[0])
            latent_vf = policy.mlp_extractor.forward_critic(features[1])
        dist = policy.action_dist
        log_std = getattr(policy, "log_std", None)
        if (
            type(dist) is ProjectedDiagGaussianDistribution
            and type(policy)._get_action_dist_from_latent
            is ProjectedPolicyMixin._get_action_dist_from_latent
            and log_std is not None
            and log_std.dim() == 1
            and log_std.requires_grad
            and th.is_grad_enabled()
        ):
            # what _get_action_dist_from_latent's proba_distribution computes (the same mean and
            # projected std, with their graph), without building and validating a Normal per
            # minibatch of which only these two tensors are read
            mean = policy.action_net(latent_pi)
            std = dist.projected_std(log_std, dist.projection.min_entropy)
            return policy.value_net(latent_vf), (mean, std.expand_as(mean))
        dist = policy._get_action_dist_from_latent(latent_pi)
        return policy.value_net(latent_vf), self._family.params(dist)

    def _acting_params(self, obs: Any) -> Params:
        with th.no_grad():
            return detach_params(self._family.params(self.policy.get_distribution(obs)))

    # --- one iteration ------------------------------------------------------------------------

    def _policy_update(self) -> None:
        """One policy iteration: projected minibatch updates, then the line search (``train``,
        PPOInq's, runs it and then writes the iteration's log)."""
        policy, family = self.policy, self._family
        eps, beta = self.current_kl_bound(), policy.min_entropy
        policy.set_training_mode(False)
        data = next(self.rollout_buffer.get())  # the whole rollout, flattened as SB3 does
        obs = data.observations
        rollout = self._acting_params(obs)
        actor = self._actor_parameters(obs)
        theta_old = [p.detach().clone() for p in actor]
        # how far the acting policy moved on this rollout's states, as the metrics callback
        # measured it at the rollout's end (for every algorithm alike)
        drift = self.entropy_history[-1] if self.entropy_history else {}
        stats = {k: float(drift[k]) for k in DRIFT_KEYS if drift.get(k) is not None}
        beta_next = self._next_bound()
        # what the schedule's step alone does to the rollout policy (0 when the bound stays)
        kl_schedule = 0.0
        if beta_next != beta:
            kl_schedule = self._kl_max_at(obs, _wide(rollout), beta_next)

        losses = self._epochs(data, rollout, eps, beta)

        policy.set_training_mode(False)
        with th.no_grad():
            projected = detach_params(
                family.project(self._acting_params(obs), rollout, eps, beta, self.exact)
            )
        step, backtracks, acting, kl_next_bound = self._line_search(
            obs, rollout, actor, theta_old, eps, beta_next, max(eps, kl_schedule)
        )
        self.last_update = TrustRegionUpdate(obs, rollout, projected, acting, eps, beta, step)
        stats.update(self._update_stats(self.last_update, backtracks))
        stats["kl_max_next_bound"] = kl_next_bound
        stats["kl_max_schedule"] = kl_schedule
        stats.update(losses["trust_region"])
        self._log(losses, stats)

    def _epochs(self, data: Any, rollout: Params, eps: float, beta: float) -> dict[str, Any]:
        """PPO's epochs of minibatch updates, with the surrogate on the projected policy."""
        policy, family = self.policy, self._family
        policy.set_training_mode(True)
        self._update_learning_rate(policy.optimizer)
        clip_range = (
            None if self.clip_range is None else self.clip_range(self._current_progress_remaining)
        )
        clip_range_vf = None
        if self.clip_range_vf is not None:
            clip_range_vf = self.clip_range_vf(self._current_progress_remaining)  # type: ignore[operator]
        log: dict[str, list[float]] = {
            k: [] for k in ("pg", "value", "entropy", "approx_kl", "clip", "reg", "active")
        }
        n = data.advantages.shape[0]
        discrete = isinstance(self.action_space, spaces.Discrete)
        stop_early = self.target_kl is not None
        loss = th.zeros(())
        continue_training = True
        # per-minibatch figures stay tensors until the end: one host sync per minibatch (the
        # projection test) instead of six
        pg, vf, ent, reg_log, clip_log = [], [], [], [], []
        # what the projections need of q alone, once for all the minibatches
        prepared = family.prepare(rollout, eps, beta)
        # compiled, a tensor, so that the graph does not specialise on (a schedule's) value
        eps_t: Any = eps
        if self.compile_projection:
            eps_t = th.tensor(eps, dtype=data.advantages.dtype, device=data.advantages.device)
        for epoch in range(self.n_epochs):
            approx_kls: list[Any] = []
            # NumPy's global state, as SB3's rollout buffer (seeded by set_random_seed)
            perm = th.as_tensor(np.random.permutation(n))  # noqa: NPY002
            # the epoch's order, gathered once; a minibatch is then a slice of each field
            obs_e = _rows(data.observations, perm)
            actions_e = data.actions[perm]
            taken_e = actions_e.long().flatten() if discrete else actions_e
            old_values_e, old_log_prob_e = data.old_values[perm], data.old_log_prob[perm]
            advantages_e, returns_e = data.advantages[perm], data.returns[perm]
            rollout_e = index_params(prepared, perm)
            for start in range(0, n, self.batch_size):
                mb = slice(start, start + self.batch_size)
                q = index_params(rollout_e, mb)
                values, raw = self._evaluate(_rows(obs_e, mb), taken_e[mb])
                with th.no_grad():
                    active = family.outside(detach_params(raw), q, eps)
                n_active = int(active.sum())
                log["active"].append(n_active / active.numel())
                if n_active:
                    _, reg, log_prob, entropy = self._terms(
                        family, raw, q, actions_e[mb], eps_t, beta, self.exact
                    )
                else:  # the projection is the identity and the regression term zero
                    reg = None
                    log_prob, entropy = family.log_prob(raw, actions_e[mb]), family.entropy(raw)
                advantages = advantages_e[mb]
                if self.normalize_advantage and len(advantages) > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
                log_ratio = log_prob - old_log_prob_e[mb]
                ratio = th.exp(log_ratio)
                if clip_range is None:
                    policy_loss = -(advantages * ratio).mean()
                else:
                    clipped = th.clamp(ratio, 1 - clip_range, 1 + clip_range)
                    policy_loss = -th.min(advantages * ratio, advantages * clipped).mean()
                    clip_log.append(((ratio - 1).abs() > clip_range).float().mean())
                values = values.flatten()
                if clip_range_vf is not None:
                    old_values = old_values_e[mb]
                    values = old_values + th.clamp(
                        values - old_values, -clip_range_vf, clip_range_vf
                    )
                value_loss = F.mse_loss(returns_e[mb], values)
                entropy_loss = -entropy.mean()
                loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss
                if reg is not None:
                    loss = loss + self.trust_region_coeff * reg
                pg.append(policy_loss.detach())
                vf.append(value_loss.detach())
                ent.append(entropy_loss.detach())
                reg_log.append(loss.new_zeros(()) if reg is None else reg.detach())
                with th.no_grad():
                    approx_kl = th.mean(th.exp(log_ratio) - 1 - log_ratio)
                if stop_early:
                    approx_kl = float(approx_kl)
                approx_kls.append(approx_kl)
                if stop_early and approx_kl > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(f"Early stopping at step {epoch}: approx_kl {approx_kl:.2f}")
                    break
                policy.optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(policy.parameters(), self.max_grad_norm)
                policy.optimizer.step()
            log["approx_kl"] = _floats(approx_kls)
            self._n_updates += 1
            if not continue_training:
                break
        log["pg"], log["value"], log["entropy"] = _floats(pg), _floats(vf), _floats(ent)
        log["reg"] = _floats(reg_log)
        log["clip"] = _floats(clip_log) if clip_range is not None else [0.0] * len(pg)
        return {
            "log": log,
            "loss": float(loss.item()),
            "clip_range": clip_range,
            "clip_range_vf": clip_range_vf,
            "trust_region": {
                "active_fraction": float(np.mean(log["active"])),
                "regression_loss": float(np.mean(log["reg"])),
            },
        }

    def _next_bound(self) -> float:
        """The bound the schedule gives the next iteration (the one the next rollout acts with)."""
        schedule = self.entropy_schedule
        if schedule is None or schedule.start is None:
            return self.policy.min_entropy
        return schedule.value(schedule.iteration)

    def _kl_max_at(self, obs: Any, wide_rollout: Params, bound: float) -> float:
        """Largest per-state KL(acting policy with entropy bound ``bound`` || rollout policy)."""
        policy = self.policy
        now = policy.min_entropy
        try:
            policy.min_entropy = bound
            acting = self._acting_params(obs)
        finally:
            policy.min_entropy = now
        return float(self._family.kl(_wide(acting), wide_rollout).max())

    def _line_search(
        self,
        obs: Any,
        rollout: Params,
        actor: list[th.nn.Parameter],
        theta_old: list[th.Tensor],
        eps: float,
        beta_next: float,
        next_tol: float,
    ) -> tuple[float, int, Params, float]:
        r"""Halve $\alpha$ in $\theta_{old} + \alpha(\theta - \theta_{old})$ until the largest
        per-state KL to the rollout policy is $\le \epsilon$ with the bound of the update and
        $\le$ ``next_tol`` with the schedule's next bound ``beta_next`` (the policy of the next
        rollout); returns $(\alpha,$ halvings, acting parameters, the largest KL with the next
        bound$)$."""
        theta_new = [p.detach().clone() for p in actor]
        wide_rollout = _wide(rollout)
        alpha = 1.0
        for backtracks in range(self.max_backtracks + 2):
            acting = self._acting_params(obs)
            kl_now = float(self._family.kl(_wide(acting), wide_rollout).max())
            kl_next = kl_now
            if beta_next != self.policy.min_entropy:
                kl_next = self._kl_max_at(obs, wide_rollout, beta_next)
            if alpha == 0.0 or (kl_now <= eps and kl_next <= next_tol):
                return alpha, backtracks, acting, kl_next
            alpha = 0.0 if backtracks == self.max_backtracks else 0.5 * alpha
            with th.no_grad():
                for p, old, new in zip(actor, theta_old, theta_new, strict=True):
                    p.copy_(old + alpha * (new - old) if alpha > 0 else old)
        raise AssertionError("unreachable: alpha = 0 returns")  # pragma: no cover

    def _update_stats(self, update: TrustRegionUpdate, backtracks: int) -> dict[str, float]:
        family = self._family
        rollout = _wide(update.rollout)
        kl = family.kl(_wide(update.acting), rollout)
        kl_proj = family.kl(_wide(update.projected), rollout)
        entropy = family.entropy(_wide(update.acting))
        return {
            "kl_bound": update.kl_bound,
            "kl_max": float(kl.max()),
            "kl_mean": float(kl.mean()),
            "kl_projected_max": float(kl_proj.max()),
            "kl_projected_mean": float(kl_proj.mean()),
            "entropy": float(entropy.mean()),
            "entropy_min": float(entropy.min()),
            "entropy_projected_min": float(family.entropy(_wide(update.projected)).min()),
            "min_entropy": update.min_entropy,
            "line_search_step": update.step,
            "line_search_backtracks": float(backtracks),
        }

    def _log(self, losses: dict[str, Any], stats: dict[str, float]) -> None:
        log = losses["log"]
        buf = self.rollout_buffer
        explained_var = explained_variance(buf.values.flatten(), buf.returns.flatten())
        self.logger.record("train/entropy_loss", np.mean(log["entropy"]))
        self.logger.record("train/policy_gradient_loss", np.mean(log["pg"]))
        self.logger.record("train/value_loss", np.mean(log["value"]))
        self.logger.record("train/approx_kl", np.mean(log["approx_kl"]))
        self.logger.record("train/clip_fraction", np.mean(log["clip"]))
        self.logger.record("train/loss", losses["loss"])
        self.logger.record("train/explained_variance", explained_var)
        if hasattr(self.policy, "log_std"):
            self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if losses["clip_range"] is not None:
            self.logger.record("train/clip_range", losses["clip_range"])
        if losses["clip_range_vf"] is not None:
            self.logger.record("train/clip_range_vf", losses["clip_range_vf"])
        for key, value in stats.items():
            self.logger.record(f"trust_region/{key}", value)
        self.trust_region_history.append({"iteration": len(self.trust_region_history), **stats})


def _wide(params: Params) -> Params:
    """float64 copies, for the bound tests (the KL of float32 parameters, without rounding)."""
    return tuple(p.double() for p in params)
