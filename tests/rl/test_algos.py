import copy
import math

import numpy as np
import pytest
import torch
from gymnasium import spaces
from sb3_contrib import TRPO
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import kl_divergence
from stable_baselines3.common.envs import IdentityEnv as IdentityEnvDiscrete
from stable_baselines3.common.envs import (
    IdentityEnvMultiBinary,
    IdentityEnvMultiDiscrete,
)
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy

import rl
import rl.envs  # noqa: F401  (registers BitFlip-v0)
from rl.algos import PPOInq, TRPOInq
from rl.callbacks import EntropyMetricsCallback, EntropyScheduleCallback, LinearEntropySchedule
from rl.policies import ProjectedActorCriticPolicy

torch.set_num_threads(1)

TOL = 1e-5  # float32 rounding of an entropy of order 1


def rollout_obs(model):
    buf = model.rollout_buffer
    return torch.as_tensor(buf.observations.reshape(-1, *buf.obs_shape))


class BoundChecker(BaseCallback):
    """After every rollout: the policy's entropy on the rollout's states is >= the bound."""

    def __init__(self):
        super().__init__()
        self.bounds, self.active, self.min_gap = [], [], []

    def _on_step(self):
        return True

    def _on_rollout_end(self):
        policy = self.model.policy
        obs = rollout_obs(self.model)
        with torch.no_grad():
            entropy = policy.get_distribution(obs).entropy()
        self.bounds.append(policy.min_entropy)
        self.min_gap.append(entropy.min().item() - policy.min_entropy)
        self.active.append(policy.entropy_stats(obs)["active"].float().mean().item())


# (env, schedule) chosen so that the projection is active in some iteration
CASES = {
    "CartPole-v1": {"entropy_start": 0.69, "entropy_end": 0.68, "learning_rate": 3e-3},
    "Pendulum-v1": {"entropy_start": 1.9, "entropy_end": 1.6},  # above the initial 1.419
    "BitFlip-v0": {"entropy_start": 1.385, "entropy_end": 1.375, "learning_rate": 3e-3},
}


def small(algo_cls, env_id, **kwargs):
    if issubclass(algo_cls, PPO):
        kwargs.setdefault("batch_size", 64)
        kwargs.setdefault("n_epochs", 4)
    else:
        kwargs.setdefault("n_critic_updates", 3)
    kwargs.setdefault("n_steps", 256)
    return algo_cls("MlpPolicy", env_id, seed=0, device="cpu", **kwargs)


@pytest.mark.slow
@pytest.mark.parametrize("algo_cls", [PPOInq, TRPOInq])
@pytest.mark.parametrize("env_id", list(CASES))
def test_trains_and_bound_holds_after_every_iteration(algo_cls, env_id):
    kwargs = dict(CASES[env_id])
    if algo_cls is TRPOInq:
        kwargs.pop("learning_rate", None)
    model = small(algo_cls, env_id, **kwargs)
    checker = BoundChecker()
    model.learn(1024, callback=checker)
    k = 4
    expected = np.linspace(kwargs["entropy_start"], kwargs["entropy_end"], k)
    np.testing.assert_allclose(checker.bounds, expected, rtol=0, atol=1e-12)
    assert min(checker.min_gap) >= -TOL
    assert max(checker.active) > 0.0, "the projection never engaged: the test would be vacuous"
    assert model.policy.min_entropy == pytest.approx(kwargs["entropy_end"])
    hist = model.entropy_history
    assert len(hist) == k
    np.testing.assert_allclose([h["min_entropy"] for h in hist], expected, atol=1e-12)
    np.testing.assert_allclose([h["active_fraction"] for h in hist], checker.active, atol=1e-6)
    assert all(h["entropy_min"] >= h["min_entropy"] - TOL for h in hist)
    assert all(h["kl_old_new"] is not None and h["kl_old_new"] >= 0 for h in hist)


class _CheckLogProbs:
    """Mixin: at the start of train(), the stored log-probs equal the policy's (same bound)."""

    max_err: list

    def train(self):
        buf = self.rollout_buffer
        obs = rollout_obs(self)
        actions = torch.as_tensor(buf.actions.reshape(-1, *buf.actions.shape[2:]))
        if isinstance(self.action_space, spaces.Discrete):
            actions = actions.long().flatten()
        stored = torch.as_tensor(buf.log_probs.reshape(-1))
        with torch.no_grad():
            _, log_prob, _ = self.policy.evaluate_actions(obs, actions)
            self.max_err.append((log_prob - stored).abs().max().item())
            # control: the same check with another bound does see the difference
            bound = self.policy.min_entropy
            self.policy.min_entropy = 0.693
            _, other, _ = self.policy.evaluate_actions(obs, actions)
            self.control_err.append((other - stored).abs().max().item())
            self.policy.min_entropy = bound
        return super().train()


class PPOChecked(_CheckLogProbs, PPOInq):
    pass


class TRPOChecked(_CheckLogProbs, TRPOInq):
    pass


@pytest.mark.slow
@pytest.mark.parametrize("cls", [PPOChecked, TRPOChecked])
def test_bound_set_at_rollout_start_logprobs_match_at_train_time(cls):
    kwargs = {"entropy_start": 0.6, "entropy_end": 0.2}
    if cls is PPOChecked:
        kwargs["learning_rate"] = 3e-3
    model = small(cls, "CartPole-v1", **kwargs)
    model.max_err, model.control_err = [], []
    model.learn(768)
    assert len(model.max_err) == 3
    assert max(model.max_err) < 1e-5
    assert max(model.control_err) > 1e-3  # a bound changed after the rollout would be caught


@pytest.mark.slow
def test_save_load_and_continued_learn_keep_the_schedule(tmp_path):
    class StopAtThirdIteration(BaseCallback):
        def _on_step(self):
            return self.model.num_timesteps <= 512

    model = small(PPOInq, "BitFlip-v0", entropy_start=1.3, entropy_end=0.1)
    model.learn(1024, callback=StopAtThirdIteration())  # planned: 4 iterations
    plan = np.linspace(1.3, 0.1, 4)
    assert model.entropy_schedule.iteration == 3  # the third rollout started, then stopped
    assert model.policy.min_entropy == pytest.approx(plan[2])
    model.save(tmp_path / "m.zip")
    loaded = PPOInq.load(tmp_path / "m.zip", env=model.get_env())
    assert loaded.policy.min_entropy == pytest.approx(plan[2])
    assert loaded.entropy_schedule == model.entropy_schedule
    for (k, a), (_, b) in zip(
        model.policy.state_dict().items(), loaded.policy.state_dict().items(), strict=True
    ):
        torch.testing.assert_close(a, b, msg=k)
    assert [h["min_entropy"] for h in loaded.entropy_history] == pytest.approx(plan[:2])
    loaded.learn(512, reset_num_timesteps=False)  # 2 more iterations: from plan[2] to the end
    bounds = [h["min_entropy"] for h in loaded.entropy_history]
    last = plan[2]
    assert bounds == pytest.approx([*plan[:2], last + (0.1 - last) / 2, 0.1])
    assert loaded.num_timesteps == 513 + 512  # the stopped rollout counted one step
    loaded.learn(512)  # reset_num_timesteps=True restarts the schedule
    assert [h["min_entropy"] for h in loaded.entropy_history[-2:]] == pytest.approx([1.3, 0.1])


@pytest.mark.slow
def test_tensorboard_metrics(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    model = small(
        TRPOInq, "CartPole-v1", entropy_start=0.69, entropy_end=0.6, tensorboard_log=tmp_path
    )
    model.learn(768)
    (run_dir,) = list(tmp_path.iterdir())
    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in (
        "policy/min_entropy",
        "policy/entropy",
        "policy/entropy_min",
        "policy/entropy_unprojected",
        "policy/active_fraction",
        "policy/kl_old_new",
    ):
        assert tag in tags, tag
    bounds = [e.value for e in acc.Scalars("policy/min_entropy")]
    np.testing.assert_allclose(bounds, [0.69, 0.645, 0.6], atol=1e-6)
    # KL(old || new) of TRPO's accepted steps: positive and of the order of its target_kl 0.01
    kls = [e.value for e in acc.Scalars("policy/kl_old_new")]
    assert all(0 < kl < 0.05 for kl in kls)


@pytest.mark.slow
def test_plain_algorithms_with_the_projected_policy():
    ppo = PPO(
        ProjectedActorCriticPolicy,
        "CartPole-v1",
        n_steps=256,
        batch_size=64,
        n_epochs=2,
        seed=0,
        policy_kwargs={"min_entropy": 0.5},
    )
    ppo.learn(512)
    assert ppo.policy.min_entropy == 0.5  # constant without the callback
    cb = EntropyScheduleCallback(LinearEntropySchedule(start=0.6, end=0.2))
    trpo = TRPO(ProjectedActorCriticPolicy, "CartPole-v1", n_steps=256, seed=0)
    trpo.learn(512, callback=cb)
    assert [h["min_entropy"] for h in cb.history] == pytest.approx([0.6, 0.2])
    assert trpo.policy.min_entropy == pytest.approx(0.2)
    with pytest.raises(ValueError, match="ProjectedActorCriticPolicy"):
        PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=64).learn(
            64, callback=EntropyScheduleCallback(LinearEntropySchedule(0.5, 0.1))
        )


@pytest.mark.slow
def test_metrics_callback_on_unprojected_ppo():
    cb = EntropyMetricsCallback()
    PPO("MlpPolicy", "BitFlip-v0", n_steps=256, batch_size=64, n_epochs=2, seed=0).learn(
        512, callback=cb
    )
    assert len(cb.history) == 2
    h = cb.history[0]
    assert h["min_entropy"] is None and h["active_fraction"] is None
    assert h["entropy"] == pytest.approx(math.log(4), abs=1e-3)
    assert h["n_episodes"] == 256 // 40 and h["return_mean"] is not None
    assert all(e["kl_old_new"] > 0 for e in cb.history)


def test_aliases_defaults_and_rejections():
    model = PPOInq("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=64)
    assert isinstance(model.policy, ProjectedActorCriticPolicy)
    assert model.entropy_schedule.start == pytest.approx(0.99 * math.log(2))
    assert model.entropy_schedule.end == 0.0
    assert model.policy.min_entropy == pytest.approx(0.99 * math.log(2))
    box = TRPOInq("MlpPolicy", "Pendulum-v1", n_steps=64, batch_size=64)
    assert box.entropy_schedule.start == pytest.approx(0.5 * math.log(2 * math.pi * math.e))
    assert box.entropy_schedule.end == pytest.approx(box.entropy_schedule.start - math.log(10))
    assert rl.PPOInq is PPOInq and rl.TRPOInq is TRPOInq
    assert issubclass(PPOInq, PPO) and issubclass(TRPOInq, TRPO)
    for cls in (PPOInq, TRPOInq):
        with pytest.raises(ValueError, match="squash_output"):
            cls("MlpPolicy", "Pendulum-v1", use_sde=True, policy_kwargs={"squash_output": True})
        with pytest.raises(ValueError, match="ActorCriticPolicy subclass"):
            cls(BasePolicy, "CartPole-v1")
        # SB3's own policy class is made projected, and policy_class is the class built
        model = cls(ActorCriticPolicy, "CartPole-v1", n_steps=64, batch_size=64)
        assert type(model.policy) is ProjectedActorCriticPolicy
        assert model.policy_class is ProjectedActorCriticPolicy
        assert set(cls.policy_aliases) == {"MlpPolicy", "CnnPolicy", "MultiInputPolicy"}
        with pytest.raises(ValueError, match="entropy_end"):
            cls("MlpPolicy", "CartPole-v1", entropy_end=float("nan"))
        with pytest.raises(ValueError, match="entropy_start"):
            cls("MlpPolicy", "CartPole-v1", entropy_start=0.7)  # > log 2
    with pytest.raises(ValueError, match="entropy_start"):  # TRPO: log n has no gradient
        TRPOInq("MlpPolicy", "CartPole-v1", entropy_start=math.log(2))
    with pytest.raises(ValueError, match="entropy_start"):  # likewise for products
        TRPOInq("MlpPolicy", IdentityEnvMultiBinary(3), entropy_start=3 * math.log(2))
    with pytest.raises(ValueError, match="entropy_end"):
        PPOInq("MlpPolicy", IdentityEnvMultiDiscrete(3), entropy_end=math.log(9) + 0.1)
    md = PPOInq("MlpPolicy", IdentityEnvMultiDiscrete(3), n_steps=64, batch_size=64)
    assert md.entropy_schedule.start == pytest.approx(0.99 * math.log(9))
    assert md.entropy_schedule.end == 0.0
    sde = PPOInq("MlpPolicy", "Pendulum-v1", use_sde=True, n_steps=64, batch_size=64)
    assert sde.entropy_schedule.start is None  # resolved from the first observations by learn
    assert sde.entropy_schedule.end == pytest.approx(box.entropy_schedule.end)
    PPOInq("MlpPolicy", "CartPole-v1", entropy_start=math.log(2), n_steps=64, batch_size=64)


def test_linear_schedule():
    s = LinearEntropySchedule(start=1.0, end=0.0)
    s.begin(5, restart=True)
    assert [s.step() for _ in range(5)] == pytest.approx([1.0, 0.75, 0.5, 0.25, 0.0])
    assert s.step() == 0.0  # past the end: clamped
    s.begin(1, restart=True)
    assert s.step() == 1.0
    # continuation from the middle of a schedule: no jump, reaches the end at the last iteration
    s.begin(5, restart=True)
    [s.step() for _ in range(2)]  # 1.0, 0.75
    s.begin(3, restart=False)
    assert [s.step() for _ in range(3)] == pytest.approx([0.5, 0.25, 0.0])
    s.begin(2, restart=False)  # after a completed schedule the bound stays at the end
    assert [s.step() for _ in range(2)] == [0.0, 0.0]
    with pytest.raises(ValueError, match="start"):
        LinearEntropySchedule(start=float("inf"), end=0.0)
    with pytest.raises(ValueError, match="n_iterations"):
        s.begin(0, restart=True)


@pytest.mark.slow
@pytest.mark.parametrize("cls", [PPOInq, TRPOInq])
@pytest.mark.parametrize("n_iterations", [1, 3])
def test_each_iteration_logs_the_kl_of_its_own_update(cls, n_iterations, tmp_path):
    """One log line per iteration, at the rollout's step, with the KL between the policy before
    and after the update trained on that rollout (on its states) and the update's train/*."""
    import pandas as pd
    from stable_baselines3.common.logger import configure

    before, after = [], []

    class KeepPolicyBeforeUpdate(BaseCallback):
        def _on_step(self):
            return True

        def _on_rollout_end(self):
            obs = rollout_obs(self.model)
            with torch.no_grad():
                before.append((obs, copy.copy(self.model.policy.get_distribution(obs))))

    class KlAfterUpdate(cls):
        def train(self):
            super().train()
            obs, old = before[-1]
            with torch.no_grad():
                after.append(float(kl_divergence(old, self.policy.get_distribution(obs)).mean()))

    model = small(KlAfterUpdate, "CartPole-v1", entropy_start=0.69, entropy_end=0.6)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(256 * n_iterations, callback=KeepPolicyBeforeUpdate())
    log = pd.read_csv(tmp_path / "progress.csv")
    assert len(log) == len(after) == n_iterations
    hist = model.entropy_history
    np.testing.assert_array_equal(log["time/total_timesteps"], [h["timesteps"] for h in hist])
    np.testing.assert_allclose(log["policy/kl_old_new"], after, rtol=1e-6)
    np.testing.assert_allclose([h["kl_old_new"] for h in hist], after, rtol=1e-6)
    assert (log["policy/kl_old_new"] > 0).all()
    train_key = "train/approx_kl" if cls is PPOInq else "train/kl_divergence_loss"
    assert log[train_key].notna().all()  # the update of the same iteration, the last one too


def _tiny(cls, env_id, **kwargs):
    kw = {"n_steps": 128, "seed": 0, "device": "cpu", **kwargs}
    if issubclass(cls, PPO):
        kw.setdefault("batch_size", 64)
        kw.setdefault("n_epochs", 2)
    else:
        kw.setdefault("n_critic_updates", 1)
    return cls("MlpPolicy", env_id, **kw)


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
@pytest.mark.parametrize("base, inq", [(PPO, PPOInq), (TRPO, TRPOInq)], ids=["PPO", "TRPO"])
def test_a_plain_zip_loads_into_the_inq_class_and_back(base, inq, env_id, tmp_path):
    """A pretrained PPO / TRPO fine-tuned with the bound: its weights load, the schedule starts
    from its default on the loaded policy; the Inq zip loads into the plain class again."""
    plain = _tiny(base, env_id)
    plain.learn(256)
    if env_id == "Pendulum-v1":  # a pretrained std, far from the initial one
        with torch.no_grad():
            plain.policy.log_std.fill_(-0.7)
        start = 0.5 * math.log(2 * math.pi * math.e) - 0.7
    else:
        start = 0.99 * math.log(2)
    plain.save(tmp_path / "plain")
    model = inq.load(tmp_path / "plain", env=plain.get_env())
    assert isinstance(model.policy, ProjectedActorCriticPolicy)
    loaded = model.policy.state_dict()
    for key, value in plain.policy.state_dict().items():
        torch.testing.assert_close(loaded[key], value, rtol=0, atol=0, msg=key)
    obs = rollout_obs(plain)
    with torch.no_grad():  # the same policy (the default bound does not bind here)
        ours = model.policy.get_distribution(obs).distribution
        theirs = plain.policy.get_distribution(obs).distribution
    for name in ("probs",) if env_id == "CartPole-v1" else ("loc", "scale"):
        torch.testing.assert_close(getattr(ours, name), getattr(theirs, name))
    checker = BoundChecker()
    model.learn(256, callback=checker)
    assert model.entropy_schedule.start == pytest.approx(start, abs=1e-6)
    assert model.entropy_history[0]["min_entropy"] == pytest.approx(start, abs=1e-6)
    assert min(checker.min_gap) >= -TOL
    model.save(tmp_path / "inq")
    back = base.load(tmp_path / "inq")
    assert back.policy.min_entropy == model.policy.min_entropy
    for key, value in model.policy.state_dict().items():
        torch.testing.assert_close(back.policy.state_dict()[key], value, rtol=0, atol=0, msg=key)
    again = inq.load(tmp_path / "inq")  # the Inq zip keeps its schedule
    assert again.entropy_schedule == model.entropy_schedule


@pytest.mark.slow
def test_a_plain_zip_loads_with_a_schedule_given_to_load(tmp_path):
    plain = _tiny(PPO, "CartPole-v1")
    plain.save(tmp_path / "plain")
    model = PPOInq.load(tmp_path / "plain", env=plain.get_env(), entropy_start=0.5, entropy_end=0.3)
    assert model.entropy_schedule.start == 0.5 and model.policy.min_entropy == 0.5
    model.learn(256)
    assert [h["min_entropy"] for h in model.entropy_history] == pytest.approx([0.5, 0.3])
    with pytest.raises(ValueError, match="entropy_start"):
        PPOInq.load(tmp_path / "plain", entropy_start=0.7)


def test_bounds_no_float_std_can_reach_are_refused_at_construction():
    top = 0.5 * math.log(2 * math.pi * math.e) + 0.5 * math.log(torch.finfo(torch.float32).max)
    top -= math.log(10)  # max_bound of a one-dimensional float32 Gaussian: 43.478
    assert rl.distributions.max_bound(spaces.Box(-1, 1, (1,))) == pytest.approx(top)
    assert rl.distributions.max_bound(spaces.Box(-1, 1, (3, 2))) == pytest.approx(6 * top)
    assert rl.distributions.max_bound(spaces.Box(-1, 1, (1,)), torch.float64) > 350
    assert rl.distributions.max_bound(spaces.Discrete(5)) == pytest.approx(math.log(5))
    # the limit: where a deviation of 10 std, squared as Normal.log_prob squares it, overflows
    for dtype in (torch.float32, torch.float64):
        std = torch.tensor(math.exp(rl.distributions.max_log_std(dtype)), dtype=dtype)
        assert torch.isfinite((9.99 * std) ** 2) and not torch.isfinite((10.01 * std) ** 2)
    for cls in (PPOInq, TRPOInq):
        for name in ("entropy_start", "entropy_end"):
            with pytest.raises(ValueError, match=rf"{name} must be <= 43.4778.*float32.*60"):
                cls("MlpPolicy", "Pendulum-v1", **{name: 60.0})
        model = cls("MlpPolicy", "Pendulum-v1", entropy_start=43.4, n_steps=64)
        with pytest.raises(ValueError, match=r"min_entropy must be <= 43.4778"):
            model.policy.min_entropy = 43.5
        for n in (2, 5):
            with pytest.raises(ValueError, match=r"entropy_start must be .*allowed range"):
                cls("MlpPolicy", IdentityEnvDiscrete(n), entropy_start=math.log(n) + 1e-3)


@pytest.mark.slow
def test_the_largest_bound_trains_without_overflow():
    """Just below the limit the std is about exp(42): rollouts and updates stay finite."""
    model = _tiny(PPOInq, "Pendulum-v1", entropy_start=43.4, entropy_end=43.4)
    model.learn(256)
    assert model.entropy_history[-1]["entropy_min"] >= 43.4 - 1e-3
    assert all(torch.isfinite(p).all() for p in model.policy.parameters())


def test_user_callbacks_of_every_form_run_after_the_schedule():
    """None, a callback, a list of them or a bare function, as SB3's learn takes them; the
    schedule runs first, so a user's callback sees the rollout's bound at its start."""
    bounds, calls = [], []

    class Bounds(BaseCallback):
        def _on_step(self):
            return True

        def _on_rollout_start(self):
            bounds.append(self.model.policy.min_entropy)

    def steps(locals_, globals_):
        calls.append(locals_["n_steps"])
        return True

    for callback, expected_bounds, expected_calls in (
        (None, [], 0),
        (Bounds(), [0.69, 0.6], 0),
        ([Bounds(), Bounds()], [0.69, 0.69, 0.6, 0.6], 0),
        (steps, [], 128),
    ):
        bounds.clear()
        calls.clear()
        model = small(PPOInq, "CartPole-v1", entropy_start=0.69, entropy_end=0.6, n_steps=64)
        model.learn(128, callback=callback)
        assert bounds == pytest.approx(expected_bounds) and len(calls) == expected_calls
        assert [h["min_entropy"] for h in model.entropy_history] == pytest.approx([0.69, 0.6])


class PolicySnapshots(BaseCallback):
    """After every rollout: a copy of the policy that collected it and the rollout's states."""

    def __init__(self):
        super().__init__()
        self.policies, self.obs = [], []

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self.policies.append(copy.deepcopy(self.model.policy))
        self.obs.append(rollout_obs(self.model))


def _torch_dist(policy, obs):
    with torch.no_grad():
        inner = policy.get_distribution(obs).distribution
    if isinstance(inner, torch.distributions.Normal):
        return torch.distributions.Independent(
            torch.distributions.Normal(inner.loc.double(), inner.scale.double()), 1
        )
    return torch.distributions.Categorical(logits=inner.logits.double())


@pytest.mark.parametrize(
    ("make", "env"),
    [
        (PPO, "Pendulum-v1"),
        (PPOInq, "CartPole-v1"),
        (TRPO, "Pendulum-v1"),
        (rl.PPOProj, "Pendulum-v1"),
    ],
)
def test_drift_is_the_per_state_kl_between_consecutive_acting_policies(make, env):
    """kl_next_* against torch.distributions on copies of the policies, every iteration."""
    metrics, snaps = EntropyMetricsCallback(), PolicySnapshots()
    model = make("MlpPolicy", env, n_steps=128, batch_size=64, seed=0, learning_rate=3e-3)
    inq = issubclass(make, PPOInq)  # keeps its own metrics
    model.learn(128 * 4, callback=snaps if inq else [snaps, metrics])
    history = model.entropy_history if inq else metrics.history
    assert len(history) == 4
    assert history[0]["kl_next_max"] is None
    for k in range(1, 4):
        obs = snaps.obs[k]
        kl = torch.distributions.kl_divergence(
            _torch_dist(snaps.policies[k], obs), _torch_dist(snaps.policies[k - 1], obs)
        )
        assert kl.max() > 0
        # the callback reads the categorical's float32 log-probabilities, this test its logits:
        # they agree to float32 rounding of probabilities of order 1
        tol = {"rel": 1e-6, "abs": 1e-6}
        assert history[k]["kl_next_max"] == pytest.approx(float(kl.max()), **tol)
        assert history[k]["kl_next_mean"] == pytest.approx(float(kl.mean()), **tol)
        assert history[k]["kl_next_p99"] == pytest.approx(float(kl.quantile(0.99)), **tol)
    if make is rl.PPOProj:  # the same figures in its trust-region log
        for entry, tr in zip(history[1:], model.trust_region_history[1:], strict=True):
            assert all(entry[key] == tr[key] for key in ("kl_next_mean", "kl_next_max"))
