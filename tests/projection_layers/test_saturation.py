"""Why a policy behind the paper's mixture can collapse, and why the tempered projection cannot.

Where the mixture acts, p = alpha r + (1 - alpha) / n with alpha = (log n - beta) / (log n - H(r)):
making r more peaked lowers H(r), hence alpha, so the projected probability of r's own argmax
*falls*, and as r saturates every derivative of p vanishes: the policy sits behind the bound,
worse than the bound allows, and cannot move. When the bound is released, p = r is the
saturated, deterministic r. A policy-gradient signal that only penalises the worse actions
swings the best action's probability up and down behind the mixture. The tempered
softmax(s z) does not depend on the logits' scale where it acts, so saturating r changes nothing,
the derivatives shrink only as 1 / scale, and the same signal converges monotonically.
"""

import torch

from projection_layers import functional as PF

BETA = 1.0  # active for the logits below: H(softmax([c, 0, 0, 0])) < 1 for c >= 3


def _probs_and_jacobian(z, method):
    def probs(x):
        return PF.softmax_entropy_projection(x, BETA, method=method).exp()

    return probs(z), torch.autograd.functional.jacobian(probs, z)


def test_saturating_r_lowers_its_argmax_and_freezes_the_mixture():
    previous = None
    for c in (3.0, 5.0, 8.0, 12.0):
        z = torch.tensor([c, 0.0, 0.0, 0.0], dtype=torch.float64)
        p, jac = _probs_and_jacobian(z, "mixture")
        if previous is not None:
            assert p[0] < previous[0]  # more peaked r, less probability on its argmax
            assert jac.abs().max() < previous[1]  # and ever smaller derivatives
        previous = (p[0], jac.abs().max())
    assert previous[1] < 1e-4  # saturated: the policy no longer responds to its logits
    # at c = 3 already, raising the argmax logit lowers its own probability
    z = torch.tensor([3.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    _, jac = _probs_and_jacobian(z, "mixture")
    assert jac[0, 0] < 0


def test_the_tempered_projection_is_scale_invariant_and_keeps_its_derivatives():
    z = torch.tensor([3.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    p3, jac3 = _probs_and_jacobian(z, "tempered")
    for c in (5.0, 8.0, 12.0):
        p, jac = _probs_and_jacobian(z * c / 3.0, "tempered")
        torch.testing.assert_close(p, p3)  # the same policy, on the bound
        torch.testing.assert_close(jac * c / 3.0, jac3)  # derivatives ~ 1 / scale only
    assert PF.softmax_entropy(p3.log()) == torch.tensor(BETA, dtype=torch.float64)
    assert (jac3.diagonal()[1:] > 0).all()  # raising a logit raises its probability


def test_pushing_down_the_worse_actions_destabilises_the_mixture_not_the_tempered_policy():
    # a policy-gradient caricature: every step lowers the log-probability of the three worse
    # actions (sampled with negative advantage); the best one is never sampled. The tempered
    # policy rises monotonically to the best policy the bound allows; behind the mixture the same
    # steps swing the best action's probability, below uniform at times (the projected
    # probabilities move against the logits)
    best = PF.softmax_entropy_projection(
        torch.tensor([3.0, 0.0, 0.0, 0.0], dtype=torch.float64), BETA, method="tempered"
    ).exp()[0]
    trajectories = {}
    for method in ("mixture", "tempered"):
        z = torch.zeros(4, dtype=torch.float64, requires_grad=True)
        opt = torch.optim.SGD([z], lr=1.0)
        p0 = []
        for _ in range(300):
            log_p = PF.softmax_entropy_projection(z, BETA, method=method)
            p0.append(log_p[0].exp().item())
            loss = log_p[1:].sum()  # minimise the worse actions' log-probabilities
            opt.zero_grad()
            loss.backward()
            opt.step()
        trajectories[method] = p0
    tempered, mixture = trajectories["tempered"], trajectories["mixture"]
    assert all(b >= a - 1e-12 for a, b in zip(tempered, tempered[1:]))
    assert abs(tempered[-1] - best.item()) < 1e-9
    assert min(mixture[50:]) < 0.25  # measured 0.139: below the uniform policy's 0.25
