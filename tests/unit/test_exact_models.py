"""The exact answers `qfleet tabular` measures against: toy-text MDPs built from
Gymnasium's transition tables, and SARSA's fixed point (the best epsilon-greedy
policy's Q). Each is checked by hand, against the env's own sampling, or by
the property that defines it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from common.mdp.gridworld import GridWorld
from common.mdp.planning import (
    MDP,
    epsilon_greedy_policy,
    epsilon_greedy_policy_iteration,
    evaluate_policy,
    q_of_policy,
    random_mdp,
    reachable_states,
    value_iteration,
)
from common.mdp.tabular import Budget, MDPEnv, q_learning
from common.mdp.toy_text import (
    NoTransitionTableError,
    initial_states,
    transition_table_mdp,
    transition_table_of,
)

LEFT, DOWN, RIGHT, UP = range(4)


# ---------------------------------------------------------------- toy-text MDPs


def test_deterministic_frozen_lake_by_hand():
    # SFFF / FHFH / FFFH / HFFG: the goal is 6 moves from the start, by going down or right first.
    env = gym.make("FrozenLake-v1", is_slippery=False)
    mdp = transition_table_mdp(transition_table_of(env), gamma=0.9)
    assert mdp.num_states == 17 and mdp.terminal.tolist() == [False] * 16 + [True]
    Q = value_iteration(mdp, tol=1e-12).Q
    np.testing.assert_allclose(Q[0], [0.9**6, 0.9**5, 0.9**5, 0.9**6], atol=1e-9)
    # Stepping right from 14 enters the goal: reward 1, then nothing (the terminal state).
    assert mdp.T[14, RIGHT, 16] == 1.0 and mdp.R[14, RIGHT] == 1.0 and Q[14, RIGHT] == pytest.approx(1.0)
    # Holes and the goal end every episode: their Q is 0, as a learner that never updates them leaves it.
    for s in (5, 7, 11, 12, 15):
        assert (Q[s] == 0).all() and (mdp.T[s, :, 16] == 1.0).all()


def test_slippery_frozen_lake_matches_the_env_sampling():
    env = gym.make("FrozenLake-v1").unwrapped
    mdp = transition_table_mdp(transition_table_of(env), gamma=0.9)
    env.reset(seed=0)
    for s, a in [(0, DOWN), (6, RIGHT), (14, RIGHT)]:
        counts = np.zeros(17)
        for _ in range(3000):
            env.s = s  # FrozenLake's state: step from s
            s2, _, terminated, _, _ = env.step(a)
            counts[16 if terminated else s2] += 1
        np.testing.assert_allclose(counts / 3000, mdp.T[s, a], atol=0.03)  # sd <= 0.009


def test_cliff_walking_optimum_is_13_steps_and_its_cliff_is_never_stood_on():
    # The classic: with gamma 1 the best path from the start walks along the cliff's edge, 13 steps of -1.
    env = gym.make("CliffWalking-v1")
    mdp = transition_table_mdp(transition_table_of(env), gamma=1.0)
    assert value_iteration(mdp, tol=1e-12).V[36] == pytest.approx(-13.0)
    # A step into the cliff goes back to the start (36), entering the goal (47) ends the episode:
    # from the start every cell is reachable but the cliff's (37..46) and the goal.
    assert initial_states(env, 48).tolist() == [36]
    reachable = reachable_states(mdp, initial_states(env, 48))
    assert np.flatnonzero(~reachable[:48]).tolist() == list(range(37, 48)) and reachable[48]


def test_taxi_never_starts_or_steps_with_the_passenger_at_the_destination():
    env = gym.make("Taxi-v4")
    mdp = transition_table_mdp(transition_table_of(env), gamma=0.9)
    reachable = reachable_states(mdp, initial_states(env, 500))[:500]
    # State = ((row * 5 + col) * 5 + passenger) * 4 + destination; passenger 4 is "in the taxi".
    passenger, destination = (np.arange(500) // 4) % 5, np.arange(500) % 4
    np.testing.assert_array_equal(reachable, passenger != destination)
    assert reachable.sum() == 400


def test_envs_without_a_table_are_refused():
    with pytest.raises(NoTransitionTableError, match="no transition table"):
        transition_table_of(gym.make("CartPole-v1"))
    with pytest.raises(NoTransitionTableError, match="outside"):
        transition_table_mdp({0: {0: [(1.0, 3, 0.0, False)]}}, gamma=0.9)
    with pytest.raises(NoTransitionTableError, match="not a table"):
        transition_table_mdp({0: {0: [(1.0, 0)]}}, gamma=0.9)


# ---------------------------------------------------------------- SARSA's fixed point


@pytest.mark.parametrize("epsilon", [0.1, 0.5])
def test_epsilon_greedy_fixed_point_on_the_grid_world(epsilon):
    mdp = GridWorld(living_reward=-0.04).to_mdp(0.9)
    result = epsilon_greedy_policy_iteration(mdp, epsilon)
    # Its defining property: Q is the Q of the epsilon-greedy policy of itself.
    np.testing.assert_allclose(q_of_policy(mdp, epsilon_greedy_policy(result.Q, epsilon)), result.Q, atol=1e-10)
    q_star = value_iteration(mdp, tol=1e-12).Q
    assert np.abs(result.Q - q_star)[~mdp.terminal].max() > 0.05  # not Q*: exploring costs value
    # No other epsilon-greedy policy does better anywhere: try every greedy action of every state, one at a time.
    V = (epsilon_greedy_policy(result.Q, epsilon) * result.Q).sum(axis=1)
    for s in np.flatnonzero(~mdp.terminal):
        for a in range(4):
            greedy = result.greedy.copy()
            greedy[s] = a
            probs = np.full((mdp.num_states, 4), epsilon / 4)
            probs[np.arange(mdp.num_states), greedy] += 1 - epsilon
            assert (evaluate_policy(mdp, probs) <= V + 1e-9).all()


def test_epsilon_zero_is_q_star_and_random_mdps_reach_the_fixed_point():
    mdp = GridWorld().to_mdp(1.0)  # gamma 1: starts from a proper policy
    np.testing.assert_allclose(
        epsilon_greedy_policy_iteration(mdp, 0.0).Q, value_iteration(mdp, tol=1e-12).Q, atol=1e-8
    )
    for seed in range(5):
        m = random_mdp(6, 3, np.random.default_rng(seed), gamma=0.8)
        Q = epsilon_greedy_policy_iteration(m, 0.3).Q
        np.testing.assert_allclose(q_of_policy(m, epsilon_greedy_policy(Q, 0.3)), Q, atol=1e-10)


# ---------------------------------------------------------------- episode budgets


def test_a_learner_stops_after_its_episodes_or_its_steps():
    # Two states: every step from 0 ends the episode, so episodes and steps are equal.
    T = np.zeros((2, 1, 2))
    T[:, 0, 1] = 1.0
    ends = MDP(T, np.array([[1.0], [0.0]]), np.array([False, True]), 0.5)

    class Counting(MDPEnv):
        steps = 0

        def step(self, action):
            Counting.steps += 1
            return super().step(action)

    q_learning(Counting(ends), num_episodes=7, gamma=0.5, lr=0.5, epsilon=0.0, rng=np.random.default_rng(0))
    assert Counting.steps == 7
    Counting.steps = 0
    q_learning(
        Counting(ends), num_steps=3, num_episodes=7, gamma=0.5, lr=0.5, epsilon=0.0, rng=np.random.default_rng(0)
    )
    assert Counting.steps == 3
    with pytest.raises(ValueError, match="neither bounds the run"):
        Budget(float("inf"), float("inf"))
    with pytest.raises(ValueError, match=">= 1"):
        Budget(0, 5)
