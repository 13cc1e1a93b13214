import copy
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy

import rl.policies
from projection_layers import (
    BernoulliEntropyProjection,
    GaussianEntropyProjection,
    SoftmaxEntropyProjection,
)
from projection_layers.functional import LOG_2PI_E, bernoulli_entropy, softmax_entropy
from rl.distributions import max_entropy
from rl.policies import (
    DEFAULT_SOFTMAX_METHOD,
    ProjectedActorCriticCnnPolicy,
    ProjectedActorCriticPolicy,
    ProjectedMultiInputActorCriticPolicy,
    ProjectedPolicyMixin,
    default_entropy_end,
    default_entropy_start,
    gaussian_entropy_log_std,
    projected_policy_class,
)
from tests.rl.fisher import assert_fisher_vector_product_finite

torch.set_num_threads(1)

OBS = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
DISCRETE = spaces.Discrete(4)
BOX = spaces.Box(-2.0, 2.0, (2,), dtype=np.float32)
MULTI_DISCRETE = spaces.MultiDiscrete([3, 4])
MULTI_BINARY = spaces.MultiBinary(3)


def make(action_space, min_entropy=None, **kwargs):
    torch.manual_seed(0)
    return ProjectedActorCriticPolicy(
        OBS, action_space, lambda _: 3e-4, min_entropy=min_entropy, **kwargs
    )


def sharpen(policy, scale=1000.0):
    """Make the soft-max policy peaked (so that bounds near log n are active)."""
    with torch.no_grad():
        policy.action_net.weight.mul_(scale)
        policy.action_net.bias.copy_(torch.linspace(-2.0, 2.0, policy.action_net.bias.numel()))


def obs_batch(n=256, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g) * 2 - 1


@pytest.mark.parametrize("beta", [0.2, 0.8, 1.3, math.log(4)])
def test_discrete_entropy_bound_holds_in_every_state(beta):
    policy = make(DISCRETE, beta)
    sharpen(policy)
    obs = obs_batch()
    entropy = policy.get_distribution(obs).entropy()
    assert entropy.min().item() >= beta - 1e-5
    stats = policy.entropy_stats(obs)
    torch.testing.assert_close(stats["entropy"], entropy)
    assert 0.0 < stats["active"].float().mean().item() <= 1.0  # the bound binds somewhere


@pytest.mark.parametrize("shift", [-3.0, -0.5, 0.0, 0.7, 4.0])
def test_box_entropy_bound_on_whole_action_distribution(shift):
    policy = make(BOX, log_std_init=-1.0)
    raw = 0.5 * 2 * LOG_2PI_E + 2 * -1.0
    policy.min_entropy = raw + shift
    obs = obs_batch()
    dist = policy.get_distribution(obs)
    entropy = dist.entropy()  # summed over the 2 action dimensions
    assert entropy.shape == (obs.shape[0],)
    assert entropy.min().item() >= raw + shift - 1e-5
    if shift > 0:  # active: Prop. 2 puts the entropy exactly on the bound
        torch.testing.assert_close(entropy, torch.full_like(entropy, raw + shift))
    else:  # inactive: identity
        torch.testing.assert_close(dist.distribution.scale, torch.full((256, 2), math.exp(-1.0)))
    stats = policy.entropy_stats(obs)
    assert bool(stats["active"].all()) == (shift > 0)
    torch.testing.assert_close(stats["entropy_unprojected"].float(), torch.full((256,), raw))


def _log_probs_and_grads(policy, obs, actions, create_graph=False):
    dist = policy.get_distribution(obs)
    lp = dist.log_prob(actions)
    params = [p for p in policy.parameters() if p.requires_grad]
    grads = torch.autograd.grad(lp.sum(), params, create_graph=create_graph, allow_unused=True)
    return lp, grads, params


@pytest.mark.parametrize(
    ("space", "method"), [(DISCRETE, None), (DISCRETE, "mixture"), (BOX, None)]
)
@pytest.mark.parametrize("beta_kind", ["inactive", "active"])
def test_distribution_equals_the_layer(space, method, beta_kind):
    """The policy's distribution (with its identity shortcut) equals the layer applied by hand."""
    policy = make(space, softmax_method=method)
    if space is DISCRETE:
        sharpen(policy)
        beta = 0.01 if beta_kind == "inactive" else 1.2
    else:
        raw = float(gaussian_entropy_log_std(policy.log_std.detach()))
        beta = raw - 1.0 if beta_kind == "inactive" else raw + 1.0
    policy.min_entropy = beta
    obs = obs_batch(64)
    dist = policy.get_distribution(obs)
    latent = policy.mlp_extractor.forward_actor(policy.extract_features(obs))
    out = policy.action_net(latent)
    if space is DISCRETE:
        stats = policy.entropy_stats(obs)
        assert bool(stats["active"].any()) == (beta_kind == "active")
        ref = SoftmaxEntropyProjection(beta, method=policy.softmax_method)(out)
        torch.testing.assert_close(dist.distribution.logits, ref, atol=1e-6, rtol=1e-6)
        actions = torch.randint(0, 4, (64,))
        ref_lp = torch.distributions.Categorical(logits=ref).log_prob(actions)
    else:
        std = GaussianEntropyProjection(beta)(policy.log_std)
        torch.testing.assert_close(dist.distribution.scale, std.expand_as(out))
        actions = torch.randn(64, 2)
        ref_lp = torch.distributions.Normal(out, std).log_prob(actions).sum(-1)
    lp, grads, params = _log_probs_and_grads(policy, obs, actions)
    ref_grads = torch.autograd.grad(ref_lp.sum(), params, allow_unused=True)
    torch.testing.assert_close(lp, ref_lp)
    for g, r in zip(grads, ref_grads, strict=True):
        if r is None:
            assert g is None or torch.count_nonzero(g) == 0
        else:
            torch.testing.assert_close(g, r, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("space", [DISCRETE, BOX])
def test_fresh_distributions_and_trpo_double_backward(space):
    """TRPO: KL(new || shallow copy of the old distribution), differentiated twice."""
    policy = make(space)
    if space is DISCRETE:
        sharpen(policy, 300.0)
        policy.min_entropy = 1.1
    else:
        policy.min_entropy = float(gaussian_entropy_log_std(policy.log_std.detach())) + 0.5
    obs = obs_batch(64)
    assert bool(policy.entropy_stats(obs)["active"].any())  # the projection is in the graph
    with torch.no_grad():
        old = copy.copy(policy.get_distribution(obs))
    new = policy.get_distribution(obs)
    assert new.distribution is not old.distribution
    params = [p for p in policy.parameters() if p.requires_grad]
    # perturb the parameters so that the KL is not at its minimum
    with torch.no_grad():
        for p in params:
            p.add_(0.01 * torch.randn_like(p))
    new = policy.get_distribution(obs)
    assert_fisher_vector_product_finite(new, old, params)


def test_min_entropy_is_a_buffer_not_a_parameter():
    policy = make(DISCRETE, 0.5)
    assert policy.min_entropy == 0.5 and isinstance(policy.min_entropy, float)
    names = [n for n, _ in policy.named_parameters()]
    assert not any("min_entropy" in n for n in names)
    state = policy.state_dict()
    key = "action_projection._min_entropy"
    assert key in state
    policy.min_entropy = 0.25
    assert state[key].item() == 0.25  # the same buffer, updated in place
    other = make(DISCRETE, 1.0)
    other.load_state_dict(policy.state_dict())
    assert other.min_entropy == 0.25
    # the optimizer does not see it
    opt_params = {id(p) for g in policy.optimizer.param_groups for p in g["params"]}
    assert id(policy.action_projection._min_entropy) not in opt_params


def test_policy_save_load_keeps_bound(tmp_path):
    policy = make(BOX, 0.3)
    policy.save(tmp_path / "policy.pt")
    loaded = ProjectedActorCriticPolicy.load(tmp_path / "policy.pt")
    assert loaded.min_entropy == pytest.approx(0.3)
    for (k, a), (_, b) in zip(
        policy.state_dict().items(), loaded.state_dict().items(), strict=True
    ):
        torch.testing.assert_close(a, b, msg=k)


@pytest.mark.parametrize("value", [math.log(4) + 1e-3, float("nan"), float("inf"), "x", None])
def test_bad_bounds_rejected(value):
    policy = make(DISCRETE, 0.5)
    with pytest.raises(ValueError, match="min_entropy"):
        policy.min_entropy = value
    assert policy.min_entropy == 0.5


def test_unsupported_options_rejected():
    with pytest.raises(ValueError, match="squash_output"):
        make(BOX, use_sde=True, squash_output=True)
    with pytest.raises(ValueError, match="action_space"):
        make(spaces.Tuple([DISCRETE, DISCRETE]))
    with pytest.raises(ValueError, match="min_entropy"):
        make(DISCRETE, 2.0)
    with pytest.raises(ValueError, match="min_entropy"):
        make(spaces.MultiDiscrete([2, 3]), math.log(6) + 0.01)
    with pytest.raises(ValueError, match="min_entropy"):
        make(spaces.MultiBinary(3), 3 * math.log(2) + 0.01)
    with pytest.raises(ValueError, match="softmax_method"):
        make(DISCRETE, softmax_method="softer")


def test_defaults():
    assert default_entropy_end(DISCRETE) == 0.0
    assert default_entropy_start(DISCRETE) == pytest.approx(0.99 * math.log(4))
    assert default_entropy_end(MULTI_DISCRETE) == 0.0 == default_entropy_end(MULTI_BINARY)
    assert default_entropy_start(MULTI_DISCRETE) == pytest.approx(0.99 * math.log(12))
    assert default_entropy_start(MULTI_BINARY) == pytest.approx(0.99 * 3 * math.log(2))
    d = 2
    assert default_entropy_end(BOX, 0.0) == pytest.approx(0.5 * d * LOG_2PI_E - d * math.log(10))
    assert default_entropy_start(BOX, torch.zeros(2)) == pytest.approx(0.5 * d * LOG_2PI_E)
    assert make(DISCRETE).min_entropy == 0.0
    policy = make(BOX, log_std_init=-0.5)
    assert policy.min_entropy == pytest.approx(default_entropy_end(BOX, -0.5))


def test_predict_on_real_env():
    env = gym.make("CartPole-v1")
    policy = ProjectedActorCriticPolicy(
        env.observation_space, env.action_space, lambda _: 3e-4, min_entropy=0.6
    )
    obs, _ = env.reset(seed=0)
    action, _ = policy.predict(obs)
    assert env.action_space.contains(int(action))


@pytest.mark.parametrize("beta", [0.2, 0.8, 1.3])
def test_exact_option_lands_on_the_bound_where_active(beta):
    closed = make(DISCRETE, beta, softmax_method="mixture")
    exact = make(DISCRETE, beta, softmax_method="mixture", exact=True)
    assert exact.softmax_method == "mixture"
    with pytest.raises(ValueError, match="exact"):  # the default method is already exact
        make(DISCRETE, beta, exact=True)
    for policy in (closed, exact):
        sharpen(policy)
    obs = obs_batch()
    stats = exact.entropy_stats(obs)
    active = stats["active"]
    assert active.any()
    ent_exact = exact.get_distribution(obs).entropy()
    ent_closed = closed.get_distribution(obs).entropy()
    torch.testing.assert_close(
        ent_exact[active], torch.full_like(ent_exact[active], beta), atol=1e-5, rtol=0
    )
    assert (ent_closed[active] > beta + 1e-4).any()  # the closed form lands inside
    torch.testing.assert_close(ent_exact[~active], ent_closed[~active])
    assert exact._get_constructor_parameters()["exact"] is True


def test_rollout_std_follows_updates_and_bound():
    """Without a graph the Box std is computed once and reused until log_std or the bound change."""
    policy = make(BOX, log_std_init=-1.0)
    raw = 0.5 * 2 * LOG_2PI_E + 2 * -1.0
    obs = obs_batch(8)

    def rollout_scale():
        return rollout_scale_of(policy, obs)

    policy.min_entropy = raw - 1.0  # inactive
    torch.testing.assert_close(rollout_scale(), torch.full((2,), math.exp(-1.0)))
    policy.min_entropy = raw + 1.0  # active: Prop. 2 adds 0.5 to each log-std
    torch.testing.assert_close(rollout_scale(), torch.full((2,), math.exp(-0.5)))
    with torch.no_grad():
        policy.log_std.add_(torch.tensor([0.0, -1.0]))  # an optimizer step, in place
    torch.testing.assert_close(rollout_scale(), torch.exp(torch.tensor([0.0, -1.0])))
    policy.load_state_dict({**policy.state_dict(), "log_std": torch.zeros(2)})
    torch.testing.assert_close(rollout_scale(), torch.ones(2))  # entropy raw + 2 >= bound
    twin = copy.deepcopy(policy)  # the cache is not copied: the copy's versions start again
    with torch.no_grad():
        twin.log_std.fill_(-3.0)
        twin.log_std.add_(1.0)
    assert twin.log_std._version == policy.log_std._version  # a stale copied cache would hit
    # log-stds of -2 give raw - 2 < bound raw + 1: each is raised by 3 / 2
    torch.testing.assert_close(rollout_scale_of(twin, obs), torch.full((2,), math.exp(-0.5)))

    # with a graph the std is recomputed, differentiable
    std = policy.get_distribution(obs).distribution.scale
    assert std.requires_grad
    # .to(device) swaps log_std's data (a new data_ptr) without bumping its version
    policy.log_std.data = torch.full((2,), -3.0)  # raised by (raw + 1 - (raw - 4)) / 2 each
    torch.testing.assert_close(rollout_scale_of(policy, obs), torch.full((2,), math.exp(-0.5)))


def rollout_scale_of(policy, obs):
    with torch.no_grad():
        return policy.get_distribution(obs).distribution.scale[0].clone()


@pytest.mark.parametrize(
    ("space", "sizes"), [(MULTI_DISCRETE, (3, 4)), (MULTI_BINARY, None)], ids=["md", "mb"]
)
def test_products_bound_on_the_whole_action_distribution(space, sizes):
    top = max_entropy(space)
    policy = make(space, 0.8 * top)
    sharpen(policy, 300.0)
    obs = obs_batch()
    dist = policy.get_distribution(obs)
    if sizes is None:
        logits = dist.distribution.logits
        assert BernoulliEntropyProjection(0.8 * top).feasible(logits).all()
        raw_logits = policy.action_net(policy.mlp_extractor.forward_actor(obs))
        raw = bernoulli_entropy(raw_logits)
    else:
        logits = torch.cat([d.logits for d in dist.distribution], -1)
        layer = SoftmaxEntropyProjection(0.8 * top, method="tempered", sizes=sizes)
        assert layer.feasible(logits).all()
        raw = softmax_entropy(policy.action_net(policy.mlp_extractor.forward_actor(obs)), sizes)
    stats = policy.entropy_stats(obs)
    torch.testing.assert_close(stats["entropy_unprojected"], raw)
    assert 0 < stats["active"].float().mean() <= 1
    active = stats["active"]
    # the shared temperature lands on the bound of the total entropy where active
    assert (dist.entropy()[active] - 0.8 * top).abs().max() < 1e-5
    assert policy.softmax_method == "tempered" and policy.min_entropy == pytest.approx(0.8 * top)
    assert make(space).min_entropy == 0.0


def test_softmax_method_default_is_one_constant(monkeypatch):
    # the tempered projection: the mixture collapses PPO-Inq on BitFlip (Fig. 2)
    assert DEFAULT_SOFTMAX_METHOD == "tempered"
    assert make(DISCRETE).action_projection.method == DEFAULT_SOFTMAX_METHOD
    monkeypatch.setattr(rl.policies, "DEFAULT_SOFTMAX_METHOD", "mixture")
    policy = make(DISCRETE, 0.5)
    assert policy.action_projection.method == "mixture"
    # the resolved method is saved, so a saved policy loads with the method it was trained with
    assert policy._get_constructor_parameters()["softmax_method"] == "mixture"
    assert make(DISCRETE, softmax_method="mixture").action_projection.method == "mixture"
    for space in (MULTI_DISCRETE, MULTI_BINARY):  # products: the tempered projection only
        assert make(space, softmax_method="tempered").softmax_method == "tempered"
        with pytest.raises(ValueError, match="single categorical"):
            make(space, softmax_method="mixture")
        with pytest.raises(ValueError, match="exact"):
            make(space, exact=True)


def test_cnn_and_multi_input_policies_use_sb3_extractors():
    from stable_baselines3.common.torch_layers import CombinedExtractor, NatureCNN

    image = spaces.Box(0, 255, (1, 36, 36), dtype=np.uint8)
    cnn = ProjectedActorCriticCnnPolicy(image, DISCRETE, lambda _: 3e-4, min_entropy=math.log(4))
    assert isinstance(cnn.features_extractor, NatureCNN)
    dict_space = spaces.Dict({"img": image, "vec": OBS, "bits": spaces.MultiBinary(2)})
    multi = ProjectedMultiInputActorCriticPolicy(dict_space, BOX, lambda _: 3e-4, min_entropy=3.5)
    assert isinstance(multi.features_extractor, CombinedExtractor)
    for policy, space in ((cnn, image), (multi, dict_space)):
        space.seed(0)
        batch = [space.sample() for _ in range(8)]
        if isinstance(space, spaces.Dict):
            obs = {k: torch.as_tensor(np.stack([b[k] for b in batch])) for k in space}
        else:
            obs = torch.as_tensor(np.stack(batch))
        dist = policy.get_distribution(obs)
        assert (dist.entropy() >= policy.min_entropy - 1e-5).all()
        assert policy.entropy_stats(obs)["active"].all()  # both bounds bind (above the start)


class _OwnHead(ActorCriticPolicy):
    """A custom policy whose distribution is built by its own override (through action_dist)."""

    def _get_action_dist_from_latent(self, latent_pi):
        return self.action_dist.proba_distribution(action_logits=2.0 * self.action_net(latent_pi))


class _OwnDistribution(ActorCriticPolicy):
    """Builds an SB3 distribution of its own, past the projected action_dist."""

    def _get_action_dist_from_latent(self, latent_pi):
        from stable_baselines3.common.distributions import CategoricalDistribution

        return CategoricalDistribution(4).proba_distribution(self.action_net(latent_pi))


def test_custom_policies_get_the_projection_or_a_clear_error():
    cls = projected_policy_class(_OwnHead)
    assert issubclass(cls, _OwnHead) and issubclass(cls, ProjectedPolicyMixin)
    assert projected_policy_class(_OwnHead) is cls and projected_policy_class(cls) is cls
    assert projected_policy_class(ActorCriticPolicy) is ProjectedActorCriticPolicy
    torch.manual_seed(0)
    policy = cls(OBS, DISCRETE, lambda _: 3e-4, min_entropy=1.2)
    sharpen(policy)
    obs = obs_batch()
    assert policy.entropy_stats(obs)["active"].any()
    assert (
        SoftmaxEntropyProjection(1.2)
        .feasible(policy.get_distribution(obs).distribution.logits)
        .all()
    )
    bad = projected_policy_class(_OwnDistribution)(OBS, DISCRETE, lambda _: 3e-4)
    with pytest.raises(ValueError, match=r"not projected.*self\.action_dist\.proba_distribution"):
        bad.get_distribution(obs)
    with pytest.raises(ValueError, match="ActorCriticPolicy subclass"):
        projected_policy_class(torch.nn.Module)


def test_gsde_policy_bound_per_state_and_initial_bound():
    policy = make(BOX, use_sde=True, log_std_init=-1.0)
    obs = obs_batch()
    raw = policy.entropy_stats(obs)["entropy_unprojected"]
    assert raw.max() - raw.min() > 0.1  # the std depends on the state
    start = policy.initial_entropy_bound(obs.numpy())
    assert start == pytest.approx(raw.min().item())
    assert policy.initial_entropy_bound() is None  # needs observations
    policy.min_entropy = raw.median().item()
    dist = policy.get_distribution(obs)
    stats = dist.entropy_stats()
    assert 0.3 < stats["active"].float().mean() < 0.7
    assert GaussianEntropyProjection(policy.min_entropy).feasible(dist.distribution.scale).all()
    action, _ = policy.predict(obs[0].numpy(), deterministic=True)
    assert action.shape == (2,)
