"""learner/variants/td.py td_loss against hand-computed values; learner/learner.py Learner."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from common.batch import SampledBatch, TransitionBatch
from common.config import ConfigError, LearnerConfig, ReplayConfig, load
from common.mdp.gridworld import GridWorld
from common.mdp.planning import epsilon_greedy_policy_iteration, random_mdp, value_iteration
from common.nets import NetSpec
from common.nets.torch_module import weights_of
from learner.learner import Learner
from learner.variants.td import bootstrap_policy, bootstrap_value, td_loss
from replay.client import LocalReplay
from replay.shard import ReplayShard

torch.set_num_threads(1)


def t(values, dtype=torch.float32, grad=False):
    return torch.tensor(values, dtype=dtype, requires_grad=grad)


def inputs(grad_next=False):
    """B = 3, A = 2.

    q          = [[1, 2], [0.5, -1], [3, 0]],  action = [1, 0, 0]  -> q_taken = [2, 0.5, 3]
    next online= [[0, 1], [2, 1], [5, 4]]      -> argmax = [1, 0, 0]
    next target= [[3, 0.5], [0.2, 4], [1, 2]]  -> at online argmax [0.5, 0.2, 1]; max [3, 4, 2]
    reward     = [1, 0, 2], discount = [0.5, 0.9, 0] (item 2 terminal), weights = [1, 0.5, 2]
    """
    return dict(
        q=t([[1.0, 2.0], [0.5, -1.0], [3.0, 0.0]], grad=True),
        next_q_online=t([[0.0, 1.0], [2.0, 1.0], [5.0, 4.0]], grad=grad_next),
        next_q_target=t([[3.0, 0.5], [0.2, 4.0], [1.0, 2.0]], grad=grad_next),
        action=t([1, 0, 0], dtype=torch.int64),
        reward=t([1.0, 0.0, 2.0]),
        discount=t([0.5, 0.9, 0.0]),
        weights=t([1.0, 0.5, 2.0]),
    )


def test_double_dqn_uses_online_argmax_and_target_value():
    x = inputs()
    loss, td, metrics, _ = td_loss(**x, double_dqn=True, huber_delta=1.0)
    # targets: 1 + 0.5*0.5 = 1.25; 0 + 0.9*0.2 = 0.18; 2 + 0*1 = 2 (terminal)
    # td = q_taken - target = [0.75, 0.32, 1.0]
    np.testing.assert_allclose(td.numpy(), [0.75, 0.32, 1.0], rtol=1e-6)
    # huber(delta=1): 0.5*0.75^2 = 0.28125, 0.5*0.32^2 = 0.0512, 0.5*1^2 = 0.5
    # weighted: 0.28125, 0.0256, 1.0 -> mean 1.30685 / 3
    assert loss.item() == pytest.approx(1.30685 / 3, rel=1e-6)
    assert metrics["losses/td_loss"] == pytest.approx(1.30685 / 3, rel=1e-6)
    assert metrics["losses/q_mean"] == pytest.approx(5.5 / 3, rel=1e-6)
    assert metrics["losses/abs_td_mean"] == pytest.approx((0.75 + 0.32 + 1.0) / 3, rel=1e-6)


def test_plain_dqn_uses_target_max():
    x = inputs()
    loss, td, _, _ = td_loss(**x, double_dqn=False, huber_delta=1.0)
    # targets: 1 + 0.5*3 = 2.5; 0 + 0.9*4 = 3.6; 2 (terminal). td = [-0.5, -3.1, 1.0]
    np.testing.assert_allclose(td.numpy(), [-0.5, -3.1, 1.0], rtol=1e-6)
    # huber: 0.125; 1*(3.1 - 0.5) = 2.6; 0.5 -> weighted 0.125, 1.3, 1.0 -> mean 2.425 / 3
    assert loss.item() == pytest.approx(2.425 / 3, rel=1e-6)


def test_terminal_discount_ignores_the_bootstrap():
    x = inputs()
    x["discount"] = t([0.0, 0.0, 0.0])
    x["next_q_target"] = t([[1e6, 1e6], [1e6, 1e6], [1e6, 1e6]])
    _, td, _, _ = td_loss(**x)
    # target = reward: td = [2 - 1, 0.5 - 0, 3 - 2]
    np.testing.assert_allclose(td.numpy(), [1.0, 0.5, 1.0], rtol=1e-6)


def test_huber_quadratic_below_delta_linear_above():
    q = t([[0.0, 0.0], [0.0, 0.0]], grad=True)
    zeros = t([[0.0, 0.0], [0.0, 0.0]])
    common = dict(
        next_q_online=zeros,
        next_q_target=zeros,
        action=t([0, 1], dtype=torch.int64),
        discount=t([0.0, 0.0]),
        weights=t([1.0, 1.0]),
    )
    # td = q_taken - target = -reward: |td| = 1.5 and 3 with delta = 2
    loss, _, _, _ = td_loss(q=q, reward=t([1.5, -3.0]), huber_delta=2.0, **common)
    # 0.5*1.5^2 = 1.125 (quadratic); 2*(3 - 0.5*2) = 4 (linear) -> mean 2.5625
    assert loss.item() == pytest.approx((1.125 + 4.0) / 2, rel=1e-6)
    # one item at a time, delta = 0.5: quadratic 0.5*0.2^2 = 0.02; linear 0.5*(0.8 - 0.25) = 0.275
    small, _, _, _ = td_loss(q=q, reward=t([0.2, 0.2]), huber_delta=0.5, **common)
    assert small.item() == pytest.approx(0.02, rel=1e-5)
    big, _, _, _ = td_loss(q=q, reward=t([-0.8, -0.8]), huber_delta=0.5, **common)
    assert big.item() == pytest.approx(0.275, rel=1e-5)


def test_importance_weights_scale_each_item():
    x = inputs()
    x["weights"] = t([1.0, 1.0, 1.0])
    unweighted, _, _, _ = td_loss(**x)
    x["weights"] = t([0.0, 0.0, 1.0])
    only_last, _, _, _ = td_loss(**x)
    # per item (double DQN): 0.28125, 0.0512, 0.5
    assert unweighted.item() == pytest.approx((0.28125 + 0.0512 + 0.5) / 3, rel=1e-6)
    assert only_last.item() == pytest.approx(0.5 / 3, rel=1e-6)


def test_gradient_flows_only_through_q():
    x = inputs(grad_next=True)
    loss, td, _, grad_q = td_loss(**x, double_dqn=True, huber_delta=1.0)
    assert not td.requires_grad
    loss.backward()
    # d loss / d q_taken_i = w_i * huber'(td_i) / B, huber'(x) = x for |x| <= delta
    expected = np.zeros((3, 2), np.float32)
    expected[0, 1] = 1.0 * 0.75 / 3
    expected[1, 0] = 0.5 * 0.32 / 3
    expected[2, 0] = 2.0 * 1.0 / 3
    np.testing.assert_allclose(x["q"].grad.numpy(), expected, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(grad_q.numpy(), expected, rtol=1e-5, atol=1e-7)  # the hand-taken gradient
    assert x["next_q_online"].grad is None
    assert x["next_q_target"].grad is None


def test_gradient_is_clipped_to_delta_above_it():
    x = inputs()
    loss, _, _, grad_q = td_loss(**x, double_dqn=False, huber_delta=1.0)
    loss.backward()
    # plain DQN td = [-0.5, -3.1, 1.0]: huber' = -0.5, -1 (clipped), 1.0
    expected = np.zeros((3, 2), np.float32)
    expected[0, 1] = 1.0 * -0.5 / 3
    expected[1, 0] = 0.5 * -1.0 / 3
    expected[2, 0] = 2.0 * 1.0 / 3
    np.testing.assert_allclose(x["q"].grad.numpy(), expected, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(grad_q.numpy(), expected, rtol=1e-5, atol=1e-7)


# -- bootstrap_epsilon: the value of the epsilon-greedy policy, not the max ------


def test_the_epsilon_bootstrap_takes_the_epsilon_greedy_value_around_the_online_argmax():
    x = inputs()
    _, td, _, _ = td_loss(**x, double_dqn=True, bootstrap_epsilon=0.2)
    # pi = 0.8 on a* (online argmax [1, 0, 0]) + 0.1 on each of the 2 actions:
    # item 0: 0.9 * 0.5 + 0.1 * 3 = 0.75 -> target 1 + 0.5 * 0.75 = 1.375, td 2 - 1.375 = 0.625
    # item 1: 0.9 * 0.2 + 0.1 * 4 = 0.58 -> target 0.9 * 0.58 = 0.522, td 0.5 - 0.522 = -0.022
    # item 2: terminal, target 2, td 1
    np.testing.assert_allclose(td.numpy(), [0.625, -0.022, 1.0], rtol=1e-5)
    _, plain, _, _ = td_loss(**x, double_dqn=False, bootstrap_epsilon=1.0)
    # epsilon 1: the uniform mean of the target's Q: [1.75, 2.1, 1.5] -> targets 1.875, 1.89, 2
    np.testing.assert_allclose(plain.numpy(), [0.125, -1.39, 1.0], rtol=1e-5)


def test_the_bootstrap_policy_sums_to_one_with_its_greedy_mass_on_the_chosen_action():
    probs = bootstrap_policy(torch.tensor([2, 0]), 4, 0.4)
    np.testing.assert_allclose(probs.numpy(), [[0.1, 0.1, 0.7, 0.1], [0.7, 0.1, 0.1, 0.1]], rtol=1e-6)


def _fixed_point_of_the_bootstrap(mdp, epsilon: float) -> np.ndarray:
    """Q = R + gamma * T . V(Q), V(Q)(s') = bootstrap_value of the target's Q at s' (the learner's target as a
    tabular backup, with the target network equal to the online one)."""
    Q = np.zeros((mdp.num_states, mdp.num_actions))
    for _ in range(10_000):
        q = torch.from_numpy(Q)
        v = bootstrap_value(q, q.argmax(dim=1), epsilon).numpy()
        v[mdp.terminal] = 0.0
        new = mdp.R + mdp.gamma * mdp.T @ v
        new[mdp.terminal] = 0.0
        if np.abs(new - Q).max() < 1e-12:
            return new
        Q = new
    raise AssertionError("the backup did not converge")


@pytest.mark.parametrize("epsilon", [0.1, 0.5])
def test_the_epsilon_bootstraps_fixed_point_is_the_best_epsilon_greedy_policys_q(epsilon):
    # Ground truth: policy iteration over epsilon-greedy policies (common/mdp/planning.py), exact.
    mdps = [GridWorld(living_reward=-0.04).to_mdp(0.9)]
    mdps += [random_mdp(6, 3, np.random.default_rng(seed), gamma=0.8) for seed in range(3)]
    for mdp in mdps:
        learned = _fixed_point_of_the_bootstrap(mdp, epsilon)
        np.testing.assert_allclose(learned, epsilon_greedy_policy_iteration(mdp, epsilon).Q, atol=1e-8)
    grid = mdps[0]
    q_star = value_iteration(grid, tol=1e-12).Q
    assert np.abs(_fixed_point_of_the_bootstrap(grid, epsilon) - q_star)[~grid.terminal].max() > 0.05
    np.testing.assert_allclose(_fixed_point_of_the_bootstrap(grid, 0.0), q_star, atol=1e-8)


def test_the_epsilon_bootstrap_is_refused_with_quantiles_and_out_of_range():
    with pytest.raises(ConfigError, match="learner.bootstrap_epsilon: not with learner.quantiles"):
        load(None, ["learner.quantiles=8", "learner.bootstrap_epsilon=0.1"])
    with pytest.raises(ConfigError, match="learner.bootstrap_epsilon"):
        load(None, ["learner.bootstrap_epsilon=1.5"])


# -- Learner ---------------------------------------------------------------------

SPEC = NetSpec(input_shape=(4,), num_actions=2, hidden=(16,))


class Publisher:
    def __init__(self):
        self.published: list[tuple[int, dict[str, np.ndarray]]] = []

    def publish(self, version, weights):
        self.published.append((version, {k: np.array(v, copy=True) for k, v in weights.items()}))


def random_batch(n: int, rng: np.random.Generator, version: int = 0) -> TransitionBatch:
    return TransitionBatch(
        obs=rng.normal(size=(n, 4)).astype(np.float32),
        action=rng.integers(0, 2, n).astype(np.int64),
        reward=rng.normal(size=n).astype(np.float32),
        next_obs=rng.normal(size=(n, 4)).astype(np.float32),
        discount=np.where(rng.random(n) < 0.2, 0.0, 0.99**3).astype(np.float32),
        priority=np.abs(rng.normal(size=n)).astype(np.float32),
        policy_version=np.full(n, version, np.int64),
    )


def learner_config(**overrides) -> LearnerConfig:
    base = dict(
        lr=1e-2,
        batch_size=8,
        hidden=[16],
        target_period=5,
        publish_period=3,
        batches_per_call=2,
        target_tau=1.0,
        double_dqn=True,
        huber_delta=1.0,
        max_grad_norm=10.0,
        device="cpu",
    )
    base.update(overrides)
    return LearnerConfig(**base)


def make_replay(seed=0):
    rcfg = ReplayConfig(num_shards=2, capacity=200, min_size=40, samples_per_insert=0.0, prioritized=True, beta=0.4)
    shards = [ReplayShard(rcfg, (4,), seed=seed + j) for j in range(2)]
    return shards, LocalReplay(shards, batch_size=8, batches_per_call=2, beta=rcfg.beta, seed=seed)


def same(a: dict, b: dict) -> bool:
    return set(a) == set(b) and all(np.array_equal(a[k], b[k]) for k in a)


def test_learner_waits_for_min_size_then_updates_and_publishes():
    rng = np.random.default_rng(0)
    shards, replay = make_replay()
    pub = Publisher()
    learner = Learner(learner_config(), SPEC, replay, pub, seed=0)
    assert learner.step() is None  # empty replay
    replay.insert(random_batch(15, rng))
    replay.insert(random_batch(15, rng))  # 15 per shard, each needs 20
    assert all(learner.step() is None for _ in range(10))
    assert learner.updates == 0 and pub.published == []
    replay.insert(random_batch(30, rng))
    replay.insert(random_batch(30, rng))
    assert all(s.ready() for s in shards)

    for i in range(1, 13):
        metrics = learner.step()
        assert metrics is not None
        assert np.isfinite(metrics["losses/td_loss"]) and "losses/grad_norm" in metrics
        assert learner.updates == i
        if i % 3 == 0:
            version, arrays = pub.published[-1]
            assert version == i == learner.updates
            assert same(arrays, weights_of(learner.online))  # the online net, as it is now
            assert same(arrays, learner.weights()[1])
    assert [v for v, _ in pub.published] == [3, 6, 9, 12]
    assert set(pub.published[0][1]) == set(SPEC.shapes())
    assert learner.weights()[0] == 12


def test_hard_target_update_every_target_period():
    rng = np.random.default_rng(1)
    _, replay = make_replay(seed=10)
    replay.insert(random_batch(100, rng))
    replay.insert(random_batch(100, rng))
    learner = Learner(learner_config(target_period=5), SPEC, replay, Publisher(), seed=1)
    initial = weights_of(learner.online)
    assert same(weights_of(learner.target), initial)
    for i in range(1, 12):
        assert learner.step() is not None
        online, target = weights_of(learner.online), weights_of(learner.target)
        if i % 5 == 0:
            assert same(target, online), f"target should equal online right after update {i}"
        else:
            assert not same(target, online), f"target should lag online after update {i}"
        if i < 5:
            assert same(target, initial)


def test_polyak_target_update():
    rng = np.random.default_rng(2)
    _, replay = make_replay(seed=20)
    replay.insert(random_batch(100, rng))
    replay.insert(random_batch(100, rng))
    learner = Learner(learner_config(target_period=1, target_tau=0.25), SPEC, replay, Publisher(), seed=2)
    before = weights_of(learner.target)
    learner.step()
    online, target = weights_of(learner.online), weights_of(learner.target)
    for k in before:  # target <- target + tau * (online - target)
        np.testing.assert_allclose(target[k], before[k] + 0.25 * (online[k] - before[k]), rtol=1e-5, atol=1e-6)


class FixedSource:
    """A BatchSource that always returns the same minibatch and records priorities."""

    def __init__(self, sampled: SampledBatch):
        self.sampled = sampled
        self.updates: list[tuple[SampledBatch, np.ndarray]] = []

    def sample(self):
        return self.sampled

    def update_priorities(self, sampled, priorities):
        self.updates.append((sampled, np.asarray(priorities)))


@pytest.mark.parametrize("double_dqn", [True, False])
def test_learner_sends_abs_td_error_back_as_priorities(double_dqn):
    rng = np.random.default_rng(3)
    batch = random_batch(8, rng, version=0)
    sampled = SampledBatch(shard=1, keys=np.arange(10, 18), batch=batch, weights=np.ones(8, np.float32))
    source = FixedSource(sampled)
    learner = Learner(learner_config(double_dqn=double_dqn), SPEC, source, Publisher(), seed=3)
    online, target = copy.deepcopy(learner.online), copy.deepcopy(learner.target)
    with torch.no_grad():
        obs, nxt = torch.from_numpy(batch.obs), torch.from_numpy(batch.next_obs)
        q = online(obs)[torch.arange(8), torch.from_numpy(batch.action)]
        chooser = online(nxt) if double_dqn else target(nxt)
        a_star = chooser.argmax(dim=1)
        boot = target(nxt)[torch.arange(8), a_star]
        expected = (q - (torch.from_numpy(batch.reward) + torch.from_numpy(batch.discount) * boot)).abs().numpy()
    learner.step()
    assert len(source.updates) == 1
    got_sampled, prios = source.updates[0]
    assert got_sampled is sampled
    np.testing.assert_allclose(prios, expected, rtol=1e-5, atol=1e-6)
    assert not same(weights_of(learner.online), weights_of(online))  # the step changed the online net
