"""rl.PPOProj: the per-state trust region holds on every state of every rollout, measured with
torch.distributions; drop-in behaviour of PPO; the line search and what it moves."""

import csv
import math

import numpy as np
import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from stable_baselines3 import PPO
from stable_baselines3.common.envs import IdentityEnvMultiBinary, IdentityEnvMultiDiscrete
from stable_baselines3.common.logger import configure
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn
from torch.distributions import (
    Bernoulli,
    Categorical,
    Independent,
    MultivariateNormal,
    Normal,
    kl_divergence,
)

import rl
from rl.ppo_proj import PPOProj
from rl.trust_region import GaussianFamily, SoftmaxFamily, gaussian_trust_region

torch.set_num_threads(1)

KL_TOL = 1e-6  # float64 KL of float32 parameters (the line search's own test is exact)
ENT_TOL = 1e-5  # float32 rounding of an entropy of order 1


# --- independent measurements: torch.distributions from a policy or from parameter rows ------


def torch_dist(policy, obs):
    """The policy's acting distribution on obs, as one torch distribution over whole actions."""
    with torch.no_grad():
        inner = policy.get_distribution(obs).distribution
    return as_whole(inner)


def as_whole(inner):
    if isinstance(inner, Normal):
        return Independent(Normal(inner.loc.double(), inner.scale.double()), 1)
    if isinstance(inner, Bernoulli):
        return Independent(Bernoulli(logits=inner.logits.double()), 1)
    if isinstance(inner, list):  # MultiCategorical: a list of factors
        return [Categorical(logits=d.logits.double()) for d in inner]
    return Categorical(logits=inner.logits.double())


def kl(p, q):
    if isinstance(p, list):
        return sum(kl_divergence(a, b) for a, b in zip(p, q, strict=True))
    return kl_divergence(p, q)


def entropy(p):
    return sum(d.entropy() for d in p) if isinstance(p, list) else p.entropy()


def from_params(family, params, like):
    """torch distribution of a parameter tuple of rl.trust_region, shaped as ``like``."""
    if isinstance(family, GaussianFamily):
        return Independent(Normal(params[0].double(), params[1].double()), 1)
    log_p = params[0].double()
    if family.bernoulli:
        pairs = log_p.reshape(log_p.shape[0], -1, 2)
        return Independent(Bernoulli(logits=pairs[..., 1] - pairs[..., 0]), 1)
    if isinstance(like, list):
        return [Categorical(logits=x) for x in torch.split(log_p, list(family.sizes), dim=-1)]
    return Categorical(logits=log_p)


def frozen_copy(policy):
    """A copy of the policy with the same parameters and bound (the rollout policy)."""
    clone = type(policy)(**policy._get_constructor_parameters())
    clone.load_state_dict(policy.state_dict())
    clone.set_training_mode(False)
    return clone


def rollout_obs(model):
    buf = model.rollout_buffer
    return torch.as_tensor(buf.observations.reshape(-1, *buf.obs_shape))


class Guarantee:
    """Wraps model.train: checks both bounds on every state of every rollout, independently."""

    def __init__(self, model):
        self.model = model
        self.train = model.train
        model.train = self
        self.kl_acting, self.kl_projected, self.kl_upcoming = [], [], []
        self.steps, self.active, self.ent_gap = [], [], []

    def __call__(self):
        model = self.model
        obs = rollout_obs(model)
        beta = model.policy.min_entropy
        eps = model.current_kl_bound()
        frozen = frozen_copy(model.policy)
        old = torch_dist(frozen, obs)
        self.train()
        assert model.policy.min_entropy == beta  # the update does not touch the schedule
        new = torch_dist(model.policy, obs)
        self.kl_acting.append(float(kl(new, old).max()) / eps)
        self.ent_gap.append(float(entropy(new).min()) - beta)
        # the policy of the next rollout: the same network with the schedule's next bound
        schedule = model.entropy_schedule
        beta_next = schedule.value(schedule.iteration)
        model.policy.min_entropy = frozen.min_entropy = beta_next
        upcoming = torch_dist(model.policy, obs)
        schedule_only = float(kl(torch_dist(frozen, obs), old).max()) / eps
        model.policy.min_entropy = frozen.min_entropy = beta
        # within eps, or no further than the schedule's step alone takes the rollout policy
        self.kl_upcoming.append(float(kl(upcoming, old).max()) / eps / max(1.0, schedule_only))
        self.ent_gap.append(float(entropy(upcoming).min()) - beta_next)
        update = model.last_update
        q = torch_dist(frozen, update.observations)  # the rollout policy, from its own copy
        proj = from_params(model._family, update.projected, q)
        self.kl_projected.append(float(kl(proj, q).max()) / eps)
        self.ent_gap.append(float(entropy(proj).min()) - beta)
        self.steps.append(update.step)
        self.active.append(model.trust_region_history[-1]["active_fraction"])

    def check(self):
        assert self.kl_acting and max(self.kl_acting) <= 1 + KL_TOL, self.kl_acting
        assert max(self.kl_projected) <= 1 + KL_TOL, self.kl_projected
        assert max(self.kl_upcoming) <= 1 + KL_TOL, self.kl_upcoming
        assert min(self.ent_gap) >= -ENT_TOL, self.ent_gap


def small(env, **kwargs):
    kwargs.setdefault("n_steps", 256)
    kwargs.setdefault("batch_size", 64)
    kwargs.setdefault("n_epochs", 4)
    kwargs.setdefault("learning_rate", 3e-3)
    return PPOProj("MlpPolicy", env, seed=0, device="cpu", **kwargs)


# (env, kwargs): a learning rate and a bound at which the projection is active and the line
# search backtracks in some iteration, and an entropy schedule that binds
SPACES = {
    "Pendulum-v1": ("Pendulum-v1", {"kl_bound": 0.01}),
    "Pendulum-v1-gSDE": ("Pendulum-v1", {"kl_bound": 0.01, "use_sde": True}),
    "CartPole-v1": ("CartPole-v1", {"kl_bound": 0.005, "learning_rate": 1e-2}),
    "MultiDiscrete": (lambda: IdentityEnvMultiDiscrete(dim=3), {"kl_bound": 0.005}),
    "MultiBinary": (lambda: IdentityEnvMultiBinary(dim=3), {"kl_bound": 0.005}),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SPACES))
def test_trust_region_and_entropy_bound_hold_on_every_rollout_state(name):
    env, kwargs = SPACES[name]
    model = small(env() if callable(env) else env, **kwargs)
    guard = Guarantee(model)
    model.learn(1024)
    guard.check()
    assert max(guard.active) > 0  # the projection acted in some minibatch
    assert min(guard.steps) < 1  # the line search backtracked in some iteration
    for entry in model.trust_region_history:
        assert entry["kl_max"] <= entry["kl_bound"]
        assert entry["entropy_min"] >= entry["min_entropy"] - ENT_TOL
    assert "kl_next_max" in model.trust_region_history[-1]


@pytest.mark.slow
def test_exact_lands_on_the_bound_and_keeps_both_bounds():
    model = small("Pendulum-v1", kl_bound=0.01, exact=True)
    guard = Guarantee(model)
    model.learn(768)
    guard.check()
    assert max(guard.kl_projected) == pytest.approx(1.0, abs=1e-4)


@pytest.mark.slow
def test_code_for_ppo_runs_with_the_class_name_changed(tmp_path):
    for cls in (PPO, rl.PPOProj):
        model = cls("MlpPolicy", "Pendulum-v1", n_steps=128, batch_size=64, n_epochs=2, seed=0)
        model.set_logger(configure(str(tmp_path / cls.__name__), ["csv"]))
        model.learn(384)  # three iterations: SB3 dumps the second's train/* values at the third
        model.save(tmp_path / "model")
        loaded = cls.load(tmp_path / "model", device="cpu")
        obs = np.zeros((1, 3), dtype=np.float32)
        a1, _ = model.predict(obs, deterministic=True)
        a2, _ = loaded.predict(obs, deterministic=True)
        np.testing.assert_array_equal(a1, a2)
        loaded.set_env(model.get_env())
        loaded.learn(128, reset_num_timesteps=False)
    assert isinstance(loaded, rl.PPOProj)
    assert loaded.kl_bound == 0.03 and loaded.clip_range is None
    assert loaded.policy.min_entropy == model.policy.min_entropy
    with open(tmp_path / "PPOProj" / "progress.csv") as f:
        header = next(csv.reader(f))
    for key in ("kl_max", "kl_next_max", "active_fraction", "line_search_step", "min_entropy"):
        assert f"trust_region/{key}" in header


@pytest.mark.slow
def test_compiled_projection_trains_as_eager_and_keeps_the_bounds(tmp_path):
    """compile_projection=True: the same training to rounding (a kl_bound schedule, so the bound
    changes between iterations without recompiling per value), the guarantee, save/load."""
    trained = {}
    for compiled in (False, True):
        model = small(
            "Pendulum-v1",
            kl_bound=lambda progress: 0.005 + 0.01 * progress,
            n_steps=128,
            compile_projection=compiled,
        )
        guard = Guarantee(model)
        model.learn(512)
        guard.check()
        assert max(guard.active) > 0
        trained[compiled] = torch.cat([p.detach().flatten() for p in model.policy.parameters()])
    torch.testing.assert_close(trained[True], trained[False], rtol=1e-4, atol=1e-5)
    del model.train  # the guard
    model.save(tmp_path / "model")
    loaded = PPOProj.load(tmp_path / "model", env=model.get_env(), device="cpu")
    assert loaded.compile_projection
    loaded.learn(128, reset_num_timesteps=False)


@pytest.mark.slow
def test_schedule_and_clipping_options():
    bounds = []

    def kl_bound(progress):
        bounds.append(progress)
        return 0.005 + 0.02 * progress

    model = small("Pendulum-v1", kl_bound=kl_bound, clip_range=0.2, n_steps=128)
    guard = Guarantee(model)
    model.learn(384)
    guard.check()
    eps = [e["kl_bound"] for e in model.trust_region_history]
    assert eps == sorted(eps, reverse=True) and len(set(eps)) == 3


@pytest.mark.slow
def test_line_search_moves_the_policy_only():
    # a bound no step can meet: the line search returns to the rollout policy (alpha = 0)
    model = small("Pendulum-v1", kl_bound=1e-9, max_backtracks=0, n_steps=128)
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    model.learn(128)
    after = model.policy.state_dict()
    actor = set(model._actor_names)
    assert model.trust_region_history[-1]["line_search_step"] == 0.0
    assert "log_std" in actor and "action_net.weight" in actor
    assert not any("value" in name for name in actor)
    for name in actor:
        torch.testing.assert_close(after[name], before[name], rtol=0, atol=0)
    assert not torch.equal(after["value_net.weight"], before["value_net.weight"])


class SharedLinear(BaseFeaturesExtractor):
    def __init__(self, observation_space):
        super().__init__(observation_space, features_dim=8)
        self.linear = nn.Linear(int(np.prod(observation_space.shape)), 8)

    def forward(self, obs):
        return torch.tanh(self.linear(obs))


@pytest.mark.slow
def test_shared_extractor_belongs_to_the_policy():
    model = small(
        "Pendulum-v1",
        n_steps=128,
        policy_kwargs={"features_extractor_class": SharedLinear, "share_features_extractor": True},
    )
    guard = Guarantee(model)
    model.learn(256)
    guard.check()
    assert "features_extractor.linear.weight" in model._actor_names
    assert "value_net.weight" not in model._actor_names


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"kl_bound": 0.0}, "kl_bound"),
        ({"kl_bound": math.nan}, "kl_bound"),
        ({"trust_region_coeff": -1.0}, "trust_region_coeff"),
        ({"max_backtracks": -1}, "max_backtracks"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PPOProj("MlpPolicy", "Pendulum-v1", device="cpu", **kwargs)


def test_compile_projection_needs_box_actions():
    with pytest.raises(ValueError, match="compile_projection=True needs Box actions"):
        PPOProj("MlpPolicy", "CartPole-v1", device="cpu", compile_projection=True)


# --- the Gaussian trust region on random and extreme inputs -----------------------------------


def _gaussians(seed, n, d, spread, full, dtype):
    g = torch.Generator().manual_seed(seed)
    mean = spread * torch.randn(n, d, generator=g, dtype=dtype)
    q_mean = spread * torch.randn(n, d, generator=g, dtype=dtype)
    log_std = spread * torch.randn(n, d, generator=g, dtype=dtype)
    q_log_std = spread * torch.randn(n, d, generator=g, dtype=dtype)
    if not full:
        return mean, log_std.exp(), q_mean, q_log_std.exp()

    def tril(log_diag):
        low = torch.tril(0.3 * torch.randn(n, d, d, generator=g, dtype=dtype), -1)
        return low + torch.diag_embed(log_diag.exp())

    return mean, tril(log_std), q_mean, tril(q_log_std)


def _torch_gaussian(mean, scale):
    if scale.dim() == mean.dim():
        return Independent(Normal(mean.double(), scale.double()), 1)
    return MultivariateNormal(mean.double(), scale_tril=scale.double())


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    d=st.sampled_from([1, 3, 6]),
    spread=st.sampled_from([0.1, 1.0, 3.0]),
    eps=st.sampled_from([1e-3, 0.03, 0.5]),
    below=st.sampled_from([0.0, 0.01, 0.2, 5.0]),
    full=st.booleans(),
    exact=st.booleans(),
    dtype=st.sampled_from([torch.float32, torch.float64]),
)
def test_gaussian_trust_region_keeps_kl_and_absolute_entropy(
    seed, d, spread, eps, below, full, exact, dtype
):
    # float32 full covariances are as accurate as the triangular solves with q's Cholesky factor
    # (the layer's documented limit): log-diagonals of spread 3 make it ill-conditioned
    assume(not (full and dtype == torch.float32 and spread > 1.0))
    mean, scale, q_mean, q_scale = _gaussians(seed, 16, d, spread, full, dtype)
    q = _torch_gaussian(q_mean, q_scale)
    # the bound sits `below` nats under q's smallest entropy: beta_s from 0 to far above eps
    beta = float(q.entropy().min()) - below
    out_mean, out_scale = gaussian_trust_region(mean, scale, q_mean, q_scale, eps, beta, exact)
    assert torch.isfinite(out_mean).all() and torch.isfinite(out_scale).all()
    pi = _torch_gaussian(out_mean, out_scale)
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    # the projected mean is a float: a step of sigma_q sqrt(2 eps) from mu_q is represented to
    # ulp(mu_q), which moves the mean part of the KL by up to sqrt(2 eps d) ulp(mu_q) / sigma_q
    q_sigma_min = q_scale if not full else torch.diagonal(q_scale, dim1=-2, dim2=-1)
    ulp = torch.finfo(dtype).eps * q_mean.abs().amax(-1).double()
    represent = math.sqrt(2 * eps * d) * ulp / q_sigma_min.amin(-1).double()
    # and the KL of a full covariance is as accurate as the solves with q's Cholesky factor
    cond = torch.linalg.cond(q_scale.double()) if full else torch.ones(16, dtype=torch.float64)
    rel = tol + 64 * torch.finfo(dtype).eps * cond
    assert bool((kl_divergence(pi, q) <= eps * (1 + rel) + tol * 1e-2 + 4 * represent).all())
    assert float(pi.entropy().min()) >= beta - tol * max(1.0, abs(beta))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gaussian_trust_region_is_finite_at_extreme_inputs(dtype):
    g = torch.Generator().manual_seed(0)
    d = 100
    q_mean = torch.randn(4, d, generator=g, dtype=dtype)
    q_std = torch.full((4, d), 1.0, dtype=dtype)
    mean = (1e3 * torch.randn(4, d, generator=g, dtype=dtype)).requires_grad_()
    log_std = torch.tensor([20.0, -20.0, 0.0, 5.0], dtype=dtype).repeat_interleave(d).view(4, d)
    log_std.requires_grad_()
    beta = float(torch.distributions.Normal(q_mean, q_std).entropy().sum(-1).min()) - 3.0
    out = gaussian_trust_region(mean, log_std.exp(), q_mean, q_std, 0.03, beta)
    (out[0].sum() + out[1].sum()).backward()
    for t in (*out, mean.grad, log_std.grad):
        assert torch.isfinite(t).all()
    pi = Independent(Normal(out[0].detach().double(), out[1].detach().double()), 1)
    q = Independent(Normal(q_mean.double(), q_std.double()), 1)
    assert float(kl_divergence(pi, q).max()) <= 0.03 * (1 + 1e-3)
    assert float(pi.entropy().min()) >= beta - 1e-3


def test_gaussian_trust_region_is_the_identity_inside_and_differentiable():
    mean, scale, q_mean, q_scale = _gaussians(0, 8, 2, 0.01, False, torch.float64)
    beta = float(_torch_gaussian(q_mean, q_scale).entropy().min()) - 1.0
    out_mean, out_scale = gaussian_trust_region(mean, scale, q_mean, q_scale, 0.5, beta)
    torch.testing.assert_close(out_mean, mean)
    torch.testing.assert_close(out_scale, scale)
    mean, scale, q_mean, q_scale = _gaussians(1, 4, 2, 1.0, False, torch.float64)
    params = (mean.requires_grad_(), scale.log().requires_grad_())

    def fn(m, log_s):
        out = gaussian_trust_region(m, log_s.exp(), q_mean, q_scale, 0.05, beta)
        return out[0].sum() + out[1].sum()

    assert torch.autograd.gradcheck(fn, params)


def test_softmax_family_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    logits = 3 * torch.randn(5, 7, generator=g)
    other = 3 * torch.randn(5, 7, generator=g)
    fam = SoftmaxFamily([3, 4])
    lp = torch.cat([torch.log_softmax(x, -1) for x in torch.split(logits, [3, 4], -1)], -1)
    lq = torch.cat([torch.log_softmax(x, -1) for x in torch.split(other, [3, 4], -1)], -1)
    p = [Categorical(logits=x) for x in torch.split(logits, [3, 4], -1)]
    q = [Categorical(logits=x) for x in torch.split(other, [3, 4], -1)]
    actions = torch.stack([d.sample() for d in p], -1)
    torch.testing.assert_close(fam.kl((lp,), (lq,)), kl(p, q))
    torch.testing.assert_close(fam.entropy((lp,)), entropy(p))
    torch.testing.assert_close(
        fam.log_prob((lp,), actions), sum(d.log_prob(a) for d, a in zip(p, actions.T, strict=True))
    )
    bits = SoftmaxFamily([2] * 7, bernoulli=True)
    b = Bernoulli(logits=logits)
    dist = type("D", (), {"distribution": b})()
    (lb,) = bits.params(dist)
    sample = b.sample()
    torch.testing.assert_close(bits.log_prob((lb,), sample), b.log_prob(sample).sum(-1))
    torch.testing.assert_close(bits.entropy((lb,)), b.entropy().sum(-1))


@pytest.mark.slow
def test_benchmark_compares_ppo_and_ppoproj(capsys):
    from experiments.benchmarks import sb3 as bench_sb3

    rows = bench_sb3.main(
        ["--steps", "32", "--reps", "1", "--envs", "Pendulum-v1", "--pairs", "PPOProj"]
    )
    assert [(r["pair"], r["variant"]) for r in rows] == [("PPOProj", "PPOProj")]
    assert rows[0]["ratio"] > 0
    assert "| Pendulum-v1 | PPO | PPOProj |" in capsys.readouterr().out


@pytest.mark.slow
def test_dict_observations_train_within_the_bound():
    from stable_baselines3.common.envs import BitFlippingEnv

    model = PPOProj(
        "MultiInputPolicy", BitFlippingEnv(n_bits=4), n_steps=64, batch_size=32, n_epochs=2, seed=0
    )
    model.learn(192)
    assert len(model.trust_region_history) == 3
    for entry in model.trust_region_history:
        assert entry["kl_max"] <= entry["kl_bound"]
        assert entry["entropy_min"] >= entry["min_entropy"] - ENT_TOL
    assert isinstance(model.last_update.observations, dict)


@pytest.mark.slow
def test_image_observations_train_and_the_shared_cnn_moves_with_the_policy():
    from stable_baselines3.common.envs import FakeImageEnv

    env = FakeImageEnv(screen_height=36, screen_width=36, n_channels=1)
    model = PPOProj("CnnPolicy", env, n_steps=64, batch_size=32, n_epochs=2, seed=0)
    model.learn(128)
    assert all(e["kl_max"] <= e["kl_bound"] for e in model.trust_region_history)
    assert "features_extractor.cnn.0.weight" in model._actor_names
    assert "value_net.weight" not in model._actor_names


@pytest.mark.parametrize("min_entropy", [-20.0, 2.5, 100.0])
def test_prepared_projection_matches_project(min_entropy: float) -> None:
    """The per-iteration preparation of q changes no value of the Gaussian projection."""
    from rl.trust_region import GaussianFamily, index_params

    family = GaussianFamily()
    gen = torch.Generator().manual_seed(0)
    q = (torch.randn(96, 3, generator=gen), torch.rand(96, 3, generator=gen) + 0.2)
    p = (
        q[0] + 0.5 * torch.randn(96, 3, generator=gen),
        q[1] * (0.5 + torch.rand(96, 3, generator=gen)),
    )
    prepared = family.prepare(q, 0.03, min_entropy)
    for rows in (slice(0, 32), slice(32, 96)):
        for exact in (False, True):
            want = family.project(
                index_params(p, rows), index_params(q, rows), 0.03, min_entropy, exact
            )
            got = family.project_prepared(
                index_params(p, rows), index_params(prepared, rows), 0.03, min_entropy, exact
            )
            for w, g in zip(want, got, strict=True):
                assert torch.equal(w, g)


def test_gaussian_family_kl_matches_layer_kl() -> None:
    """GaussianFamily.kl of diagonal Gaussians is gaussian_kl_diag, bit for bit."""
    from projection_layers.functional import gaussian_kl_diag
    from rl.trust_region import GaussianFamily

    gen = torch.Generator().manual_seed(1)
    p = (torch.randn(64, 4, generator=gen), torch.rand(64, 4, generator=gen) + 0.1)
    q = (torch.randn(64, 4, generator=gen), torch.rand(64, 4, generator=gen) + 0.1)
    assert torch.equal(GaussianFamily().kl(p, q), gaussian_kl_diag(*p, *q))
    assert torch.equal(
        GaussianFamily().kl(p, (q[0][:1], q[1][:1])), gaussian_kl_diag(*p, q[0][:1], q[1][:1])
    )
