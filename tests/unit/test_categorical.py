"""C51: learner/variants/categorical.py's projection and loss against values
worked out by hand, and a learner with learner.atoms that learns a reward's
distribution (and acts on its mean)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from batches import FixedSource, NoPublisher, one_step_rewards

from common.config import ConfigError, LearnerConfig, load
from common.nets import NetSpec, NumpyQNetwork, expected_q
from learner.learner import Learner
from learner.variants import VARIANTS, variant_for
from learner.variants.categorical import Categorical, categorical_loss, categorical_projection

torch.set_num_threads(1)


def t(values, grad=False):
    return torch.tensor(values, dtype=torch.float32, requires_grad=grad)


def test_the_projection_of_a_two_atom_case():
    """Support [0, 1]; next distribution [1/2, 1/2]; reward 0.5, discount 0.5.
    Atom 0 lands at 0.5 + 0.5 * 0 = 0.5: half its mass (1/4) to each atom.
    Atom 1 lands at 0.5 + 0.5 * 1 = 1.0, on atom 1: all its mass (1/2) there.
    So m = [1/4, 3/4]."""
    m = categorical_projection(t([[0.5, 0.5]]), t([0.5]), t([0.5]), t([0.0, 1.0]))
    torch.testing.assert_close(m, t([[0.25, 0.75]]))


@pytest.mark.parametrize(
    "reward, expected",
    [
        (0.5, [0.5, 0.5, 0.0]),  # terminal: all the mass on the reward, split between the atoms around it
        (2.0, [0.0, 0.0, 1.0]),  # exactly on an atom: all there
        (7.0, [0.0, 0.0, 1.0]),  # beyond v_max: clipped to it
        (-3.0, [1.0, 0.0, 0.0]),  # below v_min: clipped to it
    ],
)
def test_past_a_terminal_the_projection_is_the_reward_alone(reward, expected):
    m = categorical_projection(t([[0.2, 0.3, 0.5]]), t([reward]), t([0.0]), t([0.0, 1.0, 2.0]))
    torch.testing.assert_close(m, t([expected]))


def test_every_projected_row_is_a_distribution():
    rng = np.random.default_rng(0)
    probs = torch.from_numpy(rng.dirichlet(np.ones(51), size=64).astype(np.float32))
    reward = torch.from_numpy(rng.normal(0, 5, 64).astype(np.float32))
    discount = torch.from_numpy(rng.choice([0.0, 0.99**3], 64).astype(np.float32))
    m = categorical_projection(probs, reward, discount, torch.linspace(-10, 10, 51))
    assert torch.all(m >= 0)
    torch.testing.assert_close(m.sum(dim=1), torch.ones(64))


def test_the_loss_and_its_gradient_by_hand():
    """B = 1, A = 2, N = 2 on support [0, 1]; action 0 taken, its logits [0, 0]
    (p = [1/2, 1/2]). Next: action 0's logits [0, 0], action 1's [0, log 3]
    (p = [1/4, 3/4], mean 3/4 > 1/2): a* = 1 by the target (no double DQN).
    Target m: reward 0.5, discount 0.5 of [1/4, 3/4]: atom 0 (1/4) lands at 0.5
    (1/8 each way), atom 1 (3/4) at 1.0: m = [1/8, 7/8].
    loss = -(1/8 log 1/2 + 7/8 log 1/2) = log 2; d loss / d logits = p - m = [3/8, -3/8]."""
    logits = t([[[0.0, 0.0], [5.0, -5.0]]], grad=True)
    next_logits = t([[[0.0, 0.0], [0.0, math.log(3.0)]]])
    loss, per_item, metrics = categorical_loss(
        logits, None, next_logits, torch.tensor([0]), t([0.5]), t([0.5]), t([1.0]), t([0.0, 1.0]), double_dqn=False
    )
    assert float(loss.detach()) == pytest.approx(math.log(2.0))
    assert float(per_item[0]) == pytest.approx(math.log(2.0))
    loss.backward()
    np.testing.assert_allclose(logits.grad.numpy(), [[[0.375, -0.375], [0.0, 0.0]]], atol=1e-6)
    assert metrics["losses/q_mean"] == pytest.approx(0.5)  # the taken action's mean
    assert metrics["losses/abs_td_mean"] == pytest.approx(0.875 - 0.5)


def test_the_epsilon_bootstrap_projects_the_mixture_of_the_actions_distributions():
    """As above (a* = 1 by the target's means), with bootstrap_epsilon 0.5:
    pi = [1/4, 3/4]; the next distribution is 1/4 [1/2, 1/2] + 3/4 [1/4, 3/4]
    = [5/16, 11/16]. Atom 0 (5/16) lands at 0.5, 5/32 each way; atom 1 (11/16)
    at 1.0: m = [5/32, 27/32], and d loss / d logits = p - m = [11/32, -11/32]."""
    logits = t([[[0.0, 0.0], [5.0, -5.0]]], grad=True)
    next_logits = t([[[0.0, 0.0], [0.0, math.log(3.0)]]])
    loss, _, metrics = categorical_loss(
        logits,
        None,
        next_logits,
        torch.tensor([0]),
        t([0.5]),
        t([0.5]),
        t([1.0]),
        t([0.0, 1.0]),
        double_dqn=False,
        bootstrap_epsilon=0.5,
    )
    loss.backward()
    np.testing.assert_allclose(logits.grad.numpy(), [[[11 / 32, -11 / 32], [0.0, 0.0]]], atol=1e-6)
    assert metrics["losses/abs_td_mean"] == pytest.approx(27 / 32 - 0.5)


def test_double_dqn_picks_the_bootstrap_action_by_the_online_nets_q():
    # The target's own means would pick action 1 (as above); the online net prefers action 0,
    # whose next distribution [1/2, 1/2] projects to [1/4, 3/4].
    logits = t([[[0.0, 0.0], [0.0, 0.0]]], grad=True)
    next_logits = t([[[0.0, 0.0], [0.0, math.log(3.0)]]])
    _, per_item, _ = categorical_loss(
        logits, t([[1.0, 0.0]]), next_logits, torch.tensor([0]), t([0.5]), t([0.5]), t([1.0]), t([0.0, 1.0])
    )
    assert float(per_item[0]) == pytest.approx(math.log(2.0))  # -(1/4 + 3/4) log 1/2


def test_acting_uses_the_mean_of_the_distribution_in_numpy_and_torch():
    spec = NetSpec((1,), 2, (4,), atoms=3, v_min=0.0, v_max=2.0)
    logits = np.log(np.array([[[1.0, 1.0, 2.0], [4.0, 0.5, 0.5]]], np.float32))  # p = [1/4 1/4 1/2], [.8 .1 .1]
    np.testing.assert_allclose(expected_q(spec, logits), [[1.25, 0.3]], rtol=1e-6)
    np.testing.assert_allclose(expected_q(spec, torch.from_numpy(logits)).numpy(), [[1.25, 0.3]], rtol=1e-6)


def test_a_c51_learner_learns_the_distribution_of_a_random_reward():
    # One state, one action, one-step episodes whose reward is 0 or 2 with
    # probability 1/2 each, on the support [0, 1, 2]: the distribution to
    # learn is [1/2, 0, 1/2], its mean 1 (what acting reads).
    n = 256
    sampled = one_step_rewards(np.tile(np.array([0.0, 2.0], np.float32), n // 2))
    spec = NetSpec((1,), 1, (8,), atoms=3, v_min=0.0, v_max=2.0)
    config = LearnerConfig(lr=2e-2, batch_size=n, hidden=[8], atoms=3, v_min=0.0, v_max=2.0, target_period=1)
    source = FixedSource(sampled)
    learner = Learner(config, spec, source, NoPublisher(), seed=0)
    assert isinstance(learner.variant, Categorical)
    for _ in range(600):
        learner.step()
    with torch.no_grad():
        probs = learner.online.head_outputs(torch.ones(1, 1)).softmax(dim=-1).numpy()[0, 0]
    np.testing.assert_allclose(probs, [0.5, 0.0, 0.5], atol=0.05)
    _, weights = learner.weights()
    assert NumpyQNetwork(spec, weights)(np.ones((1, 1), np.float32))[0, 0] == pytest.approx(1.0, abs=0.1)
    assert source.priorities[-1].shape == (n,) and np.all(source.priorities[-1] >= 0)


def test_each_head_has_its_variant_and_the_config_refuses_two_heads():
    assert set(VARIANTS) == {"expected", "quantiles", "categorical"}
    assert isinstance(variant_for(NetSpec((1,), 2, (4,), atoms=5), LearnerConfig()), Categorical)
    with pytest.raises(ConfigError, match="learner.atoms: a head is QR-DQN's quantiles"):
        load(None, ["learner.atoms=51", "learner.quantiles=8"])
    with pytest.raises(ConfigError, match="learner.atoms: must be 0"):
        load(None, ["learner.atoms=1"])
    with pytest.raises(ConfigError, match="learner.v_max: must be > learner.v_min"):
        load(None, ["learner.atoms=51", "learner.v_min=5", "learner.v_max=5"])
