"""The projected SB3 distributions: the bound in every row, the identity where it holds, fresh
torch distributions, TRPO's double backward, gSDE's sampling, and the rejections."""

import copy
import math

import pytest
import torch
from gymnasium import spaces
from stable_baselines3.common.distributions import (
    BernoulliDistribution,
    CategoricalDistribution,
    DiagGaussianDistribution,
    MultiCategoricalDistribution,
    SquashedDiagGaussianDistribution,
    StateDependentNoiseDistribution,
)

from projection_layers import (
    BernoulliEntropyProjection,
    GaussianEntropyProjection,
    SoftmaxEntropyProjection,
)
from projection_layers.functional import LOG_2PI_E
from rl.distributions import (
    ProjectedDistribution,
    ProjectedStateDependentNoiseDistribution,
    max_entropy,
    projected_distribution,
)
from tests.rl.fisher import assert_fisher_vector_product_finite

torch.set_num_threads(1)

LATENT = 5
BATCH = 64
NVEC = (3, 4, 2)


def _latent(seed=0, batch=BATCH):
    return torch.randn(batch, LATENT, generator=torch.Generator().manual_seed(seed))


def _make(kind, beta=0.0, **kwargs):
    """(SB3 distribution, its projected twin, the head's parameters) for one kind."""
    torch.manual_seed(0)
    if kind == "gaussian":
        base = DiagGaussianDistribution(3)
        net, log_std = base.proba_distribution_net(LATENT, log_std_init=-1.0)
        params = (net, log_std)
    elif kind == "gsde":
        base = StateDependentNoiseDistribution(3)
        net, log_std = base.proba_distribution_net(LATENT, log_std_init=-1.0)
        params = (net, log_std)
    elif kind == "categorical":
        base = CategoricalDistribution(5)
        params = (base.proba_distribution_net(LATENT),)
    elif kind == "multicategorical":
        base = MultiCategoricalDistribution(list(NVEC))
        params = (base.proba_distribution_net(LATENT),)
    else:
        base = BernoulliDistribution(4)
        params = (base.proba_distribution_net(LATENT),)
    if kind == "categorical":
        kwargs.setdefault("softmax_method", "mixture")
    twin = projected_distribution(base, beta, **kwargs)  # a new object, sharing the state
    return base, twin, params


def _build(dist, params, latent, scale=1.0):
    """``proba_distribution`` as SB3's ``_get_action_dist_from_latent`` calls it."""
    out = params[0](latent) * scale
    if isinstance(dist, StateDependentNoiseDistribution):
        return dist.proba_distribution(out, params[1], latent)
    if isinstance(dist, DiagGaussianDistribution):
        return dist.proba_distribution(out, params[1])
    return dist.proba_distribution(action_logits=out)


def _feasible(kind, dist, beta):
    """The bound, checked by the layers' own ``feasible`` on the built torch distribution."""
    if kind in ("gaussian", "gsde"):
        return GaussianEntropyProjection(beta).feasible(dist.distribution.scale)
    if kind == "categorical":
        return SoftmaxEntropyProjection(beta).feasible(dist.distribution.logits)
    if kind == "multicategorical":
        logits = torch.cat([d.logits for d in dist.distribution], -1)
        return SoftmaxEntropyProjection(beta, method="tempered", sizes=NVEC).feasible(logits)
    return BernoulliEntropyProjection(beta).feasible(dist.distribution.logits)


# (kind, a bound active in some rows, the logits' scale that makes rows peaked)
ACTIVE = {
    "gaussian": (0.5 * 3 * LOG_2PI_E - 3.0 + 0.8, 1.0),  # log-std -1: raw entropy 1.257
    "gsde": (0.5 * 3 * LOG_2PI_E - 0.5, 1.0),
    "categorical": (0.8 * math.log(5), 1.5),
    "multicategorical": (0.8 * sum(math.log(n) for n in NVEC), 1.5),
    "bernoulli": (0.8 * 4 * math.log(2), 4.0),
}
KINDS = list(ACTIVE)


@pytest.mark.parametrize("kind", KINDS)
def test_bound_in_every_row_and_identity_where_it_holds(kind):
    beta, scale = ACTIVE[kind]
    base, twin, params = _make(kind, beta)
    latent = _latent()
    with torch.no_grad():
        twin = _build(twin, params, latent, scale)
        base = _build(base, params, latent, scale)
        stats = twin.entropy_stats()
    active = stats["active"]
    if kind == "gaussian":  # one std for all states: active in all of them
        assert active.all()
    else:
        assert 0 < active.float().mean() < 1, "the bound must bind in some rows only"
    assert _feasible(kind, twin, beta).all()
    torch.testing.assert_close(stats["entropy"], twin.entropy())
    torch.testing.assert_close(stats["entropy_unprojected"].float(), base.entropy().float())
    # where the bound holds the rows are SB3's (up to the rounding of normalising the logits
    # twice; exactly where it holds in every row, below)
    actions = base.get_actions()
    inactive = ~active
    torch.testing.assert_close(twin.log_prob(actions)[inactive], base.log_prob(actions)[inactive])
    if kind in ("gaussian", "gsde"):  # Prop. 2 lands on the bound where active
        torch.testing.assert_close(
            twin.entropy()[active].double(),
            torch.full((int(active.sum()),), beta, dtype=torch.float64),
            atol=1e-5,
            rtol=0,
        )
    if kind in ("multicategorical", "bernoulli"):  # tempered: on the bound where active
        assert (twin.entropy()[active] - beta).abs().max() < 1e-5
        s = stats["inverse_temperature"]
        assert ((s[active] > 0) & (s[active] < 1)).all() and (s[inactive] == 1).all()
    assert (twin.get_actions(deterministic=True) == base.get_actions(deterministic=True)).all()


@pytest.mark.parametrize("kind", KINDS)
def test_inactive_bound_is_sb3_exactly(kind):
    base, twin, params = _make(kind, -50.0 if kind in ("gaussian", "gsde") else 0.0)
    latent = _latent(1)
    with torch.no_grad():
        twin = _build(twin, params, latent, 4.0)
        base = _build(base, params, latent, 4.0)
    actions = base.get_actions()
    assert torch.equal(twin.log_prob(actions), base.log_prob(actions))
    assert torch.equal(twin.entropy(), base.entropy())
    assert not twin.entropy_stats()["active"].any()


@pytest.mark.parametrize("kind", KINDS)
def test_fresh_torch_distributions_and_trpo_double_backward(kind):
    """TRPO: KL(new || shallow copy of the old), differentiated twice, through an active
    projection."""
    beta, scale = ACTIVE[kind]
    _, twin, params = _make(kind, beta)
    latent = _latent(2)
    tensors = [p for m in params for p in (m.parameters() if hasattr(m, "parameters") else [m])]
    with torch.no_grad():
        old = copy.copy(_build(twin, params, latent, scale))
    assert old.entropy_stats()["active"].any()
    with torch.no_grad():
        for p in tensors:
            p.add_(0.05 * torch.randn_like(p))
    new = _build(twin, params, latent, scale)
    assert new.distribution is not old.distribution
    assert_fisher_vector_product_finite(new, old, tensors)


def test_gsde_actions_follow_the_projected_distribution():
    """Where the bound binds, the noise is scaled (and completed by the epsilon part) so that the
    actions have the projected std; elsewhere it is SB3's own noise."""
    beta, _ = ACTIVE["gsde"]
    base, twin, (net, log_std) = _make("gsde", beta)
    latent = _latent(3, batch=4)
    with torch.no_grad():
        twin = _build(twin, (net, log_std), latent)
        active = twin.entropy_stats()["active"]
        assert active.any() and not active.all()
        scale = twin.distribution.scale.clone()
        mean = twin.distribution.mean.clone()
        gen_state = torch.get_rng_state()
        samples = []
        for _ in range(4000):
            twin.sample_weights(log_std, batch_size=4)
            samples.append(twin.sample())
        samples = torch.stack(samples)
        # the same exploration matrices in SB3's distribution: equal noise where inactive
        torch.set_rng_state(gen_state)
        base = _build(base, (net, log_std), latent)
        base.sample_weights(log_std, batch_size=4)
        ours = copy.copy(twin)
        ours.exploration_mat, ours.exploration_matrices = (
            base.exploration_mat,
            base.exploration_matrices,
        )
        torch.testing.assert_close(ours.sample()[~active], base.sample()[~active], rtol=0, atol=0)
    std = (samples - mean).std(0)
    # 4000 draws: the relative standard error of a std is 1 / sqrt(8000) = 1.1%
    torch.testing.assert_close(std, scale, rtol=0.05, atol=0)
    torch.testing.assert_close((samples - mean).mean(0), torch.zeros_like(mean), atol=0.1, rtol=0)


def test_diag_gaussian_per_state_log_std_is_projected_per_row():
    """A custom policy may give a log-std per state: each row is projected by itself."""
    _, twin, (net, _) = _make("gaussian", 0.5 * 3 * LOG_2PI_E - 3.0)
    log_std = torch.linspace(-2.0, 0.0, BATCH).unsqueeze(-1).expand(BATCH, 3)
    dist = twin.proba_distribution(net(_latent()), log_std)
    beta = twin.min_entropy
    assert GaussianEntropyProjection(beta).feasible(dist.distribution.scale).all()
    stats = dist.entropy_stats()
    assert 0 < stats["active"].float().mean() < 1
    torch.testing.assert_close(
        dist.distribution.scale[~stats["active"]], log_std.exp()[~stats["active"]]
    )


def test_rejections_name_the_reason():
    with pytest.raises(ValueError, match="squash_output"):
        dist = StateDependentNoiseDistribution(2, squash_output=True)
        projected_distribution(dist, 0.0)
    with pytest.raises(ValueError, match="ProjectedDistribution"):
        projected_distribution(SquashedDiagGaussianDistribution(2), 0.0)
    for dist in (MultiCategoricalDistribution([2, 3]), BernoulliDistribution(3)):
        with pytest.raises(ValueError, match="mixture.*single categorical"):
            projected_distribution(dist, 0.5, softmax_method="mixture")
        with pytest.raises(ValueError, match="exact"):
            projected_distribution(dist, 0.5, exact=True)
    with pytest.raises(ValueError, match="softmax_method=.*method must be one of"):
        projected_distribution(CategoricalDistribution(3), 0.5, softmax_method="soft")
    twin = projected_distribution(CategoricalDistribution(3), 0.5, softmax_method="tempered")
    assert isinstance(twin, ProjectedDistribution) and projected_distribution(twin, 0.1) is twin
    assert isinstance(
        projected_distribution(StateDependentNoiseDistribution(2), 0.0),
        ProjectedStateDependentNoiseDistribution,
    )


def test_max_entropy():
    assert max_entropy(spaces.Discrete(5)) == pytest.approx(math.log(5))
    assert max_entropy(spaces.MultiDiscrete([3, 4])) == pytest.approx(math.log(12))
    assert max_entropy(spaces.MultiBinary(6)) == pytest.approx(6 * math.log(2))
    assert max_entropy(spaces.Box(-1, 1, (2,))) == math.inf
    with pytest.raises(ValueError, match="action_space"):
        max_entropy(spaces.Tuple([spaces.Discrete(2)]))


@pytest.mark.parametrize(
    "kind", ["gaussian", "gsde", "categorical", "multicategorical", "bernoulli"]
)
def test_twin_is_built_by_the_constructor_and_holds_every_state_of_the_base(kind):
    base, twin, _ = _make(kind, 0.5)
    assert isinstance(twin, type(base)) and isinstance(twin, ProjectedDistribution)
    assert twin is not base
    state = {k: v for k, v in vars(twin).items() if k != "projection"}
    assert state.keys() == vars(base).keys()
    for key, value in vars(base).items():
        assert state[key] is value or state[key] == value, key
