"""PPOInq and TRPOInq as drop-ins for PPO and TRPO: every policy alias, observation and action
space, with the bound checked on every state of every rollout, and SB3's conventions."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from sb3_contrib import TRPO
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import (
    BitFlippingEnv,
    FakeImageEnv,
    IdentityEnvMultiBinary,
    IdentityEnvMultiDiscrete,
)
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import CombinedExtractor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

from projection_layers import (
    BernoulliEntropyProjection,
    GaussianEntropyProjection,
    SoftmaxEntropyProjection,
)
from rl.algos import PPOInq, TRPOInq
from rl.callbacks import rollout_observations
from rl.distributions import max_entropy
from rl.policies import ProjectedActorCriticPolicy, ProjectedPolicyMixin

torch.set_num_threads(1)

IMAGE = spaces.Box(0, 255, (36, 36, 1), dtype=np.uint8)  # NatureCNN's smallest input
OBSERVATIONS = {
    "flat": ("MlpPolicy", spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)),
    "image": ("CnnPolicy", IMAGE),
    "dict+image": (
        "MultiInputPolicy",
        spaces.Dict(
            {
                "img": spaces.Box(0, 255, (1, 36, 36), dtype=np.uint8),
                "vec": spaces.Box(-1.0, 1.0, (3,), dtype=np.float32),
                "key": spaces.Discrete(3),
            }
        ),
    ),
    "goal": (  # GoalEnv-style, as SB3's BitFlippingEnv
        "MultiInputPolicy",
        spaces.Dict(
            {
                "observation": spaces.MultiBinary(4),
                "achieved_goal": spaces.MultiBinary(4),
                "desired_goal": spaces.MultiDiscrete([2, 2, 2, 2]),
            }
        ),
    ),
}
ACTIONS = {
    "box": spaces.Box(-1.0, 1.0, (2,), dtype=np.float32),
    "gsde": spaces.Box(-1.0, 1.0, (2,), dtype=np.float32),
    "discrete": spaces.Discrete(4),
    "multidiscrete": spaces.MultiDiscrete([3, 4]),
    "multibinary": spaces.MultiBinary(3),
}


class SpacesEnv(gym.Env):
    """Observations drawn from any space; the reward prefers actions near 0.5 (flattened)."""

    def __init__(self, observation_space, action_space, ep_length=16):
        self.observation_space, self.action_space = observation_space, action_space
        self.ep_length = ep_length

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.observation_space.seed(seed)
        self.t = 0
        return self.observation_space.sample(), {}

    def step(self, action):
        self.t += 1
        flat = spaces.flatten(self.action_space, action).astype(np.float64)
        reward = -float(np.square(flat - 0.5).sum())
        return self.observation_space.sample(), reward, False, self.t >= self.ep_length, {}


def independent_entropy_check(policy, obs):
    """Per state: is H(pi(.|s)) >= beta? By the layers' feasible checks on the torch
    distribution the policy builds (not by its own entropy)."""
    beta = policy.min_entropy
    with torch.no_grad():
        dist = policy.get_distribution(obs)
    space = policy.action_space
    if isinstance(space, spaces.Box):
        return GaussianEntropyProjection(beta).feasible(dist.distribution.scale)
    if isinstance(space, spaces.Discrete):
        return SoftmaxEntropyProjection(beta).feasible(dist.distribution.logits)
    if isinstance(space, spaces.MultiDiscrete):
        logits = torch.cat([d.logits for d in dist.distribution], -1)
        layer = SoftmaxEntropyProjection(beta, method="tempered", sizes=space.nvec.tolist())
        return layer.feasible(logits)
    return BernoulliEntropyProjection(beta).feasible(dist.distribution.logits)


class RolloutChecker(BaseCallback):
    """At the end of every rollout (the bound of that rollout in force): the bound on every
    state, the active share, and the stored log-probabilities equal to the policy's."""

    def __init__(self):
        super().__init__()
        self.bounds, self.active, self.feasible, self.log_prob_err = [], [], [], []

    def _on_step(self):
        return True

    def _on_rollout_end(self):
        policy, buf = self.model.policy, self.model.rollout_buffer
        obs = rollout_observations(self.model)
        self.bounds.append(policy.min_entropy)
        self.feasible.append(bool(independent_entropy_check(policy, obs).all()))
        self.active.append(float(policy.entropy_stats(obs)["active"].float().mean()))
        actions = torch.as_tensor(buf.actions.reshape(-1, *buf.actions.shape[2:])).float()
        if isinstance(policy.action_space, spaces.Discrete):
            actions = actions.long().flatten()
        with torch.no_grad():
            _, log_prob, _ = policy.evaluate_actions(obs, actions)
        stored = torch.as_tensor(buf.log_probs.reshape(-1))
        self.log_prob_err.append(float((log_prob - stored).abs().max()))


def _schedule(action):
    """Bounds that bind in the first iterations: above the initial entropy for Gaussians,
    the default 0.99 of the maximum for the products, whose logits are sharpened."""
    if action == "box":
        return {"entropy_start": 2 * 1.4189 + 0.5, "entropy_end": 2 * 1.4189 - 0.5}
    if action == "gsde":  # start: the default (the smallest entropy at the first observations)
        return {"entropy_end": -3.0}
    return {"entropy_end": 0.9 * max_entropy(ACTIONS[action])}


def build(algo_cls, obs_name, action, seed=0):
    policy, obs_space = OBSERVATIONS[obs_name]
    env = make_vec_env(lambda: SpacesEnv(obs_space, ACTIONS[action]), n_envs=2, seed=seed)
    policy_kwargs = {"net_arch": [16]}
    if policy == "CnnPolicy":
        policy_kwargs["features_extractor_kwargs"] = {"features_dim": 16}
    if policy == "MultiInputPolicy":
        policy_kwargs["features_extractor_kwargs"] = {"cnn_output_dim": 16}
    kwargs = {"n_steps": 32, "batch_size": 32, "seed": seed, "device": "cpu"}
    if algo_cls is PPOInq:
        kwargs.update(n_epochs=2, learning_rate=3e-3)
    else:
        kwargs.update(n_critic_updates=2)
    if action == "gsde":
        kwargs["use_sde"] = True
        policy_kwargs["log_std_init"] = -1.0
    model = algo_cls(policy, env, policy_kwargs=policy_kwargs, **_schedule(action), **kwargs)
    if not isinstance(model.action_space, spaces.Box):  # peaked logits, so 0.99 max binds
        with torch.no_grad():
            model.policy.action_net.weight.mul_(100.0)
    return model, env


@pytest.mark.slow
@pytest.mark.parametrize("action", list(ACTIONS))
@pytest.mark.parametrize("obs_name", list(OBSERVATIONS))
@pytest.mark.parametrize("algo_cls", [PPOInq, TRPOInq], ids=["PPOInq", "TRPOInq"])
def test_every_combination_trains_keeps_the_bound_and_saves(algo_cls, obs_name, action, tmp_path):
    model, env = build(algo_cls, obs_name, action)
    checker = RolloutChecker()
    model.learn(3 * 64, callback=checker)
    schedule = model.entropy_schedule
    assert len(checker.bounds) == 3
    np.testing.assert_allclose(
        checker.bounds, np.linspace(schedule.start, schedule.end, 3), rtol=0, atol=1e-12
    )
    assert all(checker.feasible), checker.feasible
    # the projection was in the graph of an update (TRPO: differentiated twice)
    assert max(checker.active[:-1]) > 0, "the projection never engaged: the test would be vacuous"
    assert max(checker.log_prob_err) < 1e-4  # rollout and update saw the same distribution
    hist = model.entropy_history
    assert [h["min_entropy"] for h in hist] == pytest.approx(checker.bounds, abs=1e-12)
    assert all(h["entropy_min"] >= h["min_entropy"] - 1e-4 for h in hist)
    assert all(h["kl_old_new"] is not None for h in hist)
    assert all(torch.isfinite(p).all() for p in model.policy.parameters())

    model.save(tmp_path / "model.zip")
    loaded = type(model).load(tmp_path / "model.zip", env=env, device="cpu")
    assert isinstance(loaded.policy, ProjectedPolicyMixin)
    assert loaded.policy.min_entropy == model.policy.min_entropy
    assert loaded.entropy_schedule == schedule
    for (k, a), (_, b) in zip(
        model.policy.state_dict().items(), loaded.policy.state_dict().items(), strict=True
    ):
        torch.testing.assert_close(a, b, msg=k)
    obs = env.reset()
    np.testing.assert_array_equal(
        model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0]
    )
    loaded.learn(64, reset_num_timesteps=False)  # goes on from the bound in force (the end)
    assert loaded.policy.min_entropy == pytest.approx(schedule.end)


# --- the same program with the base class and with the Inq class ---------------------------


def _program(cls, env, policy="MlpPolicy", tmp_path=None, **kwargs):
    """Typical SB3 user code, with only the class given."""
    kw = {"n_steps": 64, "batch_size": 64, "seed": 0, "device": "cpu"}
    if issubclass(cls, TRPO):
        kw["n_critic_updates"] = 2
    model = cls(policy, env, **kw, **kwargs)
    model.learn(128)
    venv = model.get_env()
    obs = venv.reset()
    action, _ = model.predict(obs, deterministic=True)
    assert venv.action_space.contains(action[0])
    evaluate_policy(model, venv, n_eval_episodes=1)
    if tmp_path is not None:
        model.save(tmp_path / "m")
        cls.load(tmp_path / "m", env=venv)
    return model


ISSUE_EXAMPLES = {
    "CnnPolicy, images": (
        "CnnPolicy",
        lambda: FakeImageEnv(screen_height=40, screen_width=40, n_channels=1, discrete=True),
        {},
    ),
    "MultiInputPolicy, GoalEnv": ("MultiInputPolicy", lambda: BitFlippingEnv(n_bits=4), {}),
    "class, CombinedExtractor": (
        None,
        lambda: BitFlippingEnv(n_bits=4),
        {"policy_kwargs": {"features_extractor_class": CombinedExtractor}},
    ),
    "ProjectedActorCriticPolicy, CombinedExtractor": (
        ProjectedActorCriticPolicy,
        lambda: BitFlippingEnv(n_bits=4),
        {"policy_kwargs": {"features_extractor_class": CombinedExtractor}},
    ),
    "MultiDiscrete": ("MlpPolicy", lambda: IdentityEnvMultiDiscrete(4), {}),
    "MultiBinary": ("MlpPolicy", lambda: IdentityEnvMultiBinary(4), {}),
    "gSDE": ("MlpPolicy", lambda: "Pendulum-v1", {"use_sde": True}),
}


class MyActorCriticPolicy(ActorCriticPolicy):
    """A user's subclass."""


@pytest.mark.slow
@pytest.mark.parametrize("example", list(ISSUE_EXAMPLES))
@pytest.mark.parametrize("pair", [(PPO, PPOInq), (TRPO, TRPOInq)], ids=["PPO", "TRPO"])
def test_code_for_the_base_class_runs_with_the_inq_class(pair, example, tmp_path):
    policy, make_env, kwargs = ISSUE_EXAMPLES[example]
    for cls in pair:  # the same code, with the base class then with the Inq class
        model = _program(cls, make_env(), policy or ActorCriticPolicy, tmp_path, **kwargs)
    assert isinstance(model.policy, ProjectedPolicyMixin)
    assert model.entropy_history and model.entropy_history[-1]["entropy_min"] is not None


@pytest.mark.slow
@pytest.mark.parametrize("cls, base", [(PPOInq, PPO), (TRPOInq, TRPO)], ids=["PPO", "TRPO"])
def test_custom_policy_class_is_projected_and_loads_into_both_classes(cls, base, tmp_path):
    model = _program(cls, "CartPole-v1", MyActorCriticPolicy, tmp_path)
    assert issubclass(model.policy_class, MyActorCriticPolicy)
    assert issubclass(model.policy_class, ProjectedPolicyMixin)
    assert isinstance(model.policy, MyActorCriticPolicy)
    assert isinstance(model.policy, ProjectedPolicyMixin)
    for loader in (cls, base):
        loaded = loader.load(tmp_path / "m")
        assert isinstance(loaded.policy, MyActorCriticPolicy)
        assert isinstance(loaded.policy, ProjectedPolicyMixin)
        assert loaded.policy.min_entropy == model.policy.min_entropy


def test_nested_dict_observations_rejected_as_by_sb3_and_flattened_they_work():
    nested = spaces.Dict(
        {"a": spaces.Box(-1, 1, (2,)), "b": spaces.Dict({"c": spaces.Discrete(3)})}
    )
    env = SpacesEnv(nested, spaces.Discrete(2))
    for cls in (PPO, PPOInq):
        with pytest.raises(NotImplementedError, match="Nested observation spaces"):
            cls("MultiInputPolicy", env)
    flat = gym.wrappers.FlattenObservation(SpacesEnv(nested, spaces.Discrete(2)))
    model = PPOInq("MlpPolicy", flat, n_steps=32, batch_size=32, seed=0, device="cpu")
    model.learn(32)
    assert model.entropy_history[0]["entropy_min"] >= model.entropy_history[0]["min_entropy"]


# --- SB3 conventions -------------------------------------------------------------------------


@pytest.mark.slow
def test_tb_log_name_defaults_as_sb3(tmp_path):
    for cls in (PPOInq, TRPOInq):
        kw = {} if cls is PPOInq else {"n_critic_updates": 1}
        model = cls(
            "MlpPolicy", "CartPole-v1", n_steps=32, batch_size=32, tensorboard_log=tmp_path, **kw
        )
        model.learn(32)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["PPO_1", "TRPO_1"]


def test_cpu_recommendation_warning_kept():
    """SB3 warns when its MlpPolicy is put on another device than the CPU; so do the Inq
    classes (not for CNNs). The meta device stands in for a GPU."""
    for base, inq in ((PPO, PPOInq), (TRPO, TRPOInq)):
        for policy, expected in (("MlpPolicy", True), ("CnnPolicy", False)):
            for cls in (base, inq):
                env = FakeImageEnv(screen_height=36, screen_width=36)
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    cls(policy, env, device="meta")
                hits = [w for w in caught if "primarily intended to run on the CPU" in str(w)]
                assert len(hits) == expected, (cls.__name__, policy)


@pytest.mark.slow
def test_vecnormalize_subproc_set_env_custom_objects_progress_bar(tmp_path):
    venv = VecNormalize(make_vec_env("Pendulum-v1", n_envs=2, seed=0))
    model = PPOInq("MlpPolicy", venv, n_steps=32, batch_size=32, seed=0, device="cpu")
    model.learn(64, progress_bar=True)
    model.save(tmp_path / "m")
    venv.save(tmp_path / "vecnormalize.pkl")
    stats = VecNormalize.load(tmp_path / "vecnormalize.pkl", make_vec_env("Pendulum-v1", n_envs=2))
    loaded = PPOInq.load(
        tmp_path / "m", env=stats, custom_objects={"learning_rate": 1e-4, "n_epochs": 1}
    )
    assert loaded.learning_rate == 1e-4 and loaded.n_epochs == 1
    assert loaded.policy.min_entropy == model.policy.min_entropy
    loaded.learn(64, reset_num_timesteps=False)
    subproc = SubprocVecEnv([lambda: gym.make("CartPole-v1")] * 2)
    try:
        trpo = TRPOInq(
            "MlpPolicy", subproc, n_steps=32, batch_size=64, n_critic_updates=1, device="cpu"
        )
        trpo.learn(64)
        trpo.set_env(DummyVecEnv([lambda: gym.make("CartPole-v1")] * 2))
        trpo.learn(64, reset_num_timesteps=False)
    finally:
        subproc.close()
    assert len(trpo.entropy_history) == 2


def test_deterministic_predict_equals_the_base_class_with_the_same_weights():
    """The projections keep the mode: argmax (mixture and tempering keep the order of the
    logits), the sign of Bernoulli logits, the Gaussian mean."""
    envs = {
        "Discrete": ("CartPole-v1", {}),
        "MultiDiscrete": (IdentityEnvMultiDiscrete(4), {}),
        "MultiBinary": (IdentityEnvMultiBinary(4), {}),
        "Box": ("Pendulum-v1", {}),
        "gSDE": ("Pendulum-v1", {"use_sde": True}),
    }
    for env, kwargs in envs.values():
        inq = PPOInq("MlpPolicy", env, seed=0, device="cpu", **kwargs)
        base = PPO("MlpPolicy", inq.get_env(), seed=1, device="cpu", **kwargs)
        base.policy.load_state_dict(inq.policy.state_dict(), strict=False)
        with torch.no_grad():
            inq.policy.action_net.weight.mul_(300.0)
            base.policy.action_net.weight.mul_(300.0)
        top = max_entropy(inq.action_space)
        # (below the maximum: there the projection is uniform, whose argmax is the first action)
        inq.policy.min_entropy = 0.99 * top if math.isfinite(top) else 5.0
        inq.observation_space.seed(0)
        obs = np.stack([inq.observation_space.sample() for _ in range(64)])
        active = inq.policy.entropy_stats(inq.policy.obs_to_tensor(obs)[0])["active"]
        assert active.any(), env
        a, _ = inq.predict(obs, deterministic=True)
        b, _ = base.predict(obs, deterministic=True)
        np.testing.assert_array_equal(a, b)
