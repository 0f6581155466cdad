"""The reference learners converge to the exact answers of common.mdp.planning on the grid world.

Tolerances are stated per test; each run has a fixed seed, and its error at
that seed is well inside the tolerance (about half of it, or less).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from common.mdp.gridworld import GridWorld, GridWorldEnv
from common.mdp.planning import (
    MDP,
    epsilon_greedy_policy,
    evaluate_policy,
    greedy_policy,
    q_of_policy,
    random_mdp,
    value_iteration,
)
from common.mdp.tabular import (
    MDPEnv,
    constant_lr,
    epsilon_greedy,
    linear_q_learning,
    one_hot_features,
    polynomial_lr,
    q_learning,
    sarsa,
    state_index,
    td0,
)

GAMMA = 0.9
LR = polynomial_lr(1.0, 1.0, scale=3.0)  # 3 / (3 + n) per (s, a): Robbins-Monro


class ExploringStarts(gym.Wrapper):
    """Each episode starts in a uniformly random non-terminal cell (coverage; Q* and Q^pi are unchanged)."""

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self._starts = np.random.default_rng(seed)
        state = int(self._starts.integers(self.env.unwrapped.world.terminal_state))
        return self.env.reset(seed=seed, options={"state": state})


def grid() -> tuple[gym.Env, MDP]:
    env = ExploringStarts(GridWorldEnv())
    return env, GridWorld().to_mdp(GAMMA)


def self_loop(gamma: float) -> MDP:
    """One state that pays 1 and stays, forever: V = Q = 1 / (1 - gamma)."""
    return MDP(np.ones((1, 1, 1)), np.ones((1, 1)), np.array([False]), gamma)


# ---------------------------------------------------------------- helpers


def test_epsilon_greedy_samples_its_stated_distribution():
    q = np.array([0.0, 2.0, 1.0, 2.0])
    rng = np.random.default_rng(0)
    n = 40_000
    counts = np.bincount([epsilon_greedy(q, 0.4, rng) for _ in range(n)], minlength=4)
    expected = epsilon_greedy_policy(q[None], 0.4)[0]  # [0.1, 0.7, 0.1, 0.1]: ties to the lowest index
    np.testing.assert_allclose(expected, [0.1, 0.7, 0.1, 0.1])
    np.testing.assert_allclose(counts / n, expected, atol=0.01)  # sd <= 0.0025


def test_state_index_and_schedules():
    assert state_index(np.array([0, 0, 1, 0], dtype=np.float32)) == 2
    assert state_index(3) == 3 and state_index(np.int64(5)) == 5
    assert constant_lr(0.3)(10**6) == 0.3
    lr = polynomial_lr(0.5, 1.0, scale=10.0)
    assert lr(0) == 0.5 and lr(10) == pytest.approx(0.25) and lr(90) == pytest.approx(0.05)


# ---------------------------------------------------------------- convergence on the grid world


def test_q_learning_converges_to_q_star():
    env, mdp = grid()
    Q = q_learning(env, num_steps=200_000, gamma=GAMMA, lr=LR, epsilon=1.0, rng=np.random.default_rng(0))
    q_star = value_iteration(mdp, tol=1e-12).Q
    live = ~mdp.terminal
    error = np.abs(Q - q_star)[live]
    assert error.max() < 0.05 and error.mean() < 0.01
    assert (greedy_policy(Q)[live] == greedy_policy(q_star)[live]).all()
    assert (Q[~live] == 0).all()  # the terminal state is never updated


def test_td0_converges_to_the_exact_value_of_its_policy():
    env, mdp = grid()
    uniform = np.full((mdp.num_states, mdp.num_actions), 0.25)
    V = td0(env, uniform, num_steps=80_000, gamma=GAMMA, lr=LR, rng=np.random.default_rng(1))
    exact = evaluate_policy(mdp, uniform)
    assert np.abs(V - exact)[~mdp.terminal].max() < 0.03
    # A deterministic policy works too: the optimal one, whose exact value is V*.
    optimal = greedy_policy(value_iteration(mdp).Q)
    V = td0(env, optimal, num_steps=50_000, gamma=GAMMA, lr=LR, rng=np.random.default_rng(2))
    assert np.abs(V - evaluate_policy(mdp, optimal))[~mdp.terminal].max() < 0.05


def test_sarsa_converges_to_q_of_its_epsilon_greedy_policy():
    epsilon = 0.3
    env, mdp = grid()
    Q = sarsa(env, num_steps=200_000, gamma=GAMMA, lr=LR, epsilon=epsilon, rng=np.random.default_rng(0))
    live = ~mdp.terminal
    # Q of the epsilon-greedy policy of SARSA's own table, by exact policy evaluation.
    q_pi = q_of_policy(mdp, epsilon_greedy_policy(Q, epsilon))
    assert np.abs(Q - q_pi)[live].max() < 0.05
    # Independently: the best epsilon-greedy policy's Q, by policy iteration over epsilon-greedy policies.
    q_soft = np.zeros_like(Q)
    for _ in range(100):
        q_next = q_of_policy(mdp, epsilon_greedy_policy(q_soft, epsilon))
        if np.abs(q_next - q_soft).max() < 1e-12:
            break
        q_soft = q_next
    assert np.abs(Q - q_soft)[live].max() < 0.05
    # That target is not Q*: SARSA learned on-policy values, not Q-learning's.
    q_star = value_iteration(mdp).Q
    assert np.abs(q_soft - q_star)[live].max() > 0.2


def test_q_learning_directly_on_an_mdp_sampler():
    mdp = random_mdp(4, 2, np.random.default_rng(5), gamma=0.5, concentration=5.0)
    Q = q_learning(MDPEnv(mdp), num_steps=30_000, gamma=0.5, lr=LR, epsilon=1.0, rng=np.random.default_rng(0))
    assert np.abs(Q - value_iteration(mdp).Q).max() < 0.05


# ---------------------------------------------------------------- fitted Q with linear features


def test_linear_fitted_q_with_one_hot_features_is_tabular_q_learning():
    env, mdp = grid()
    S, A = mdp.num_states, mdp.num_actions
    lr = polynomial_lr(0.5, 0.7, scale=100.0)  # a schedule of the step number
    kwargs = dict(num_steps=20_000, gamma=GAMMA, lr=lr, epsilon=0.5)
    theta = linear_q_learning(env, one_hot_features(S, A), S * A, rng=np.random.default_rng(9), **kwargs)
    Q = q_learning(env, rng=np.random.default_rng(9), lr_per_pair=False, **kwargs)
    assert np.abs(Q).max() > 0.1  # it learned something
    np.testing.assert_allclose(theta.reshape(S, A), Q, atol=1e-6, rtol=0)
    # A different seed gives a different sample stream and different numbers.
    other = q_learning(env, rng=np.random.default_rng(10), lr_per_pair=False, **kwargs)
    assert np.abs(other - Q).max() > 1e-3


def test_linear_fitted_q_steps_along_the_feature_vector():
    # phi = 2 * one-hot: Q = 2 theta and the SGD step theta += alpha * delta * phi moves Q by 4 alpha delta,
    # so alpha / 4 on these features is tabular Q-learning with alpha.
    env, mdp = grid()
    S, A = mdp.num_states, mdp.num_actions
    table = one_hot_features(S, A)
    kwargs = dict(num_steps=5_000, gamma=GAMMA, epsilon=0.5)
    theta = linear_q_learning(
        env, lambda obs: 2.0 * table(obs), S * A, lr=0.1 / 4, rng=np.random.default_rng(3), **kwargs
    )
    Q = q_learning(env, lr=0.1, rng=np.random.default_rng(3), lr_per_pair=False, **kwargs)
    assert np.abs(Q).max() > 0.1
    np.testing.assert_allclose(2.0 * theta.reshape(S, A), Q, atol=1e-6, rtol=0)


# ---------------------------------------------------------------- terminated vs truncated


@pytest.mark.parametrize("learner", ["td0", "q_learning", "sarsa", "linear"])
def test_truncation_bootstraps_and_termination_does_not(learner):
    gamma = 0.5
    rng = np.random.default_rng(0)
    kwargs = dict(num_steps=3_000, gamma=gamma, lr=LR if learner != "linear" else polynomial_lr(1.0, 1.0, 3.0), rng=rng)

    def learn(env):
        if learner == "td0":
            return td0(env, np.zeros(env.observation_space.n, dtype=np.int64), **kwargs)[0]
        if learner == "q_learning":
            return q_learning(env, epsilon=0.0, **kwargs)[0, 0]
        if learner == "sarsa":
            return sarsa(env, epsilon=0.0, **kwargs)[0, 0]
        return linear_q_learning(
            env, one_hot_features(env.observation_space.n, 1), env.observation_space.n, epsilon=0.0, **kwargs
        )[0]

    # Every episode is cut after one step, but the state's value is still 1 / (1 - gamma) = 2.
    truncated = gym.wrappers.TimeLimit(MDPEnv(self_loop(gamma)), max_episode_steps=1)
    assert learn(truncated) == pytest.approx(2.0, abs=0.02)
    # A step into a terminal state pays 1 and nothing after it.
    T = np.zeros((2, 1, 2))
    T[:, 0, 1] = 1.0
    ends = MDP(T, np.array([[1.0], [0.0]]), np.array([False, True]), gamma)
    assert learn(MDPEnv(ends)) == pytest.approx(1.0, abs=1e-6)


def test_learners_are_reproducible_from_the_seed():
    env, _ = grid()
    runs = [
        q_learning(env, num_steps=2_000, gamma=GAMMA, lr=LR, epsilon=0.5, rng=np.random.default_rng(4))
        for _ in range(2)
    ]
    np.testing.assert_array_equal(*runs)
    runs = [
        sarsa(env, num_steps=2_000, gamma=GAMMA, lr=LR, epsilon=0.5, rng=np.random.default_rng(4)) for _ in range(2)
    ]
    np.testing.assert_array_equal(*runs)
