"""Exact MDP solvers: hand-solved models, and agreement between independent methods."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.mdp.gridworld import GridWorld
from common.mdp.planning import (
    MDP,
    ImproperPolicyError,
    MDPError,
    NotConvergedError,
    bellman_residual,
    epsilon_greedy_policy,
    evaluate_policy,
    greedy_policy,
    greedy_policy_from_v,
    iterative_policy_evaluation,
    policy_iteration,
    policy_matrix,
    proper_policy,
    q_of_policy,
    q_value_iteration,
    random_mdp,
    value_iteration,
)

TOL = 1e-10
PROPERTY = settings(max_examples=40, deadline=None)


def stay_or_quit(gamma: float) -> MDP:
    """State 0: action 0 pays 1 and stays, action 1 pays 5 and ends. State 1: terminal.

    By hand: V(0) = max(1 / (1 - gamma), 5); Q(0, 0) = 1 + gamma V(0), Q(0, 1) = 5.
    """
    T = np.zeros((2, 2, 2))
    T[0, 0, 0] = 1.0
    T[0, 1, 1] = 1.0
    T[1, :, 1] = 1.0
    R = np.array([[1.0, 5.0], [0.0, 0.0]])
    return MDP(T, R, np.array([False, True]), gamma)


def mdps(gamma_one: bool = False):
    """Random MDPs; with gamma_one, gamma = 1 and at least one terminal state (all policies proper)."""

    @st.composite
    def build(draw):
        S = draw(st.integers(2, 7))
        A = draw(st.integers(1, 4))
        seed = draw(st.integers(0, 2**32 - 1))
        if not gamma_one:
            gamma = draw(st.floats(0.05, 0.95))
            return random_mdp(S, A, np.random.default_rng(seed), gamma=gamma, num_terminal=draw(st.integers(0, S - 1)))
        mdp = random_mdp(S, A, np.random.default_rng(seed), gamma=1.0, num_terminal=draw(st.integers(1, S - 1)))
        # Every live step ends the episode with probability >= 0.05, so values stay O(20) and
        # value iteration converges in a few hundred backups.
        exit_prob = draw(st.floats(0.05, 0.5))
        to_terminal = np.zeros_like(mdp.T)
        to_terminal[:, :, np.flatnonzero(mdp.terminal)[0]] = 1.0
        T = np.where(mdp.terminal[:, None, None], mdp.T, (1 - exit_prob) * mdp.T + exit_prob * to_terminal)
        return MDP(T, mdp.R, mdp.terminal, 1.0)

    return build()


# ---------------------------------------------------------------- validation


def test_mdp_validates_shapes_probabilities_terminals_and_gamma():
    good = stay_or_quit(0.9)
    with pytest.raises(MDPError, match="shape"):
        MDP(good.T[:, :, :1], good.R, good.terminal, 0.9)
    with pytest.raises(MDPError, match="R must have shape"):
        MDP(good.T, good.R[:, :1], good.terminal, 0.9)
    with pytest.raises(MDPError, match="terminal must have shape"):
        MDP(good.T, good.R, good.terminal[:1], 0.9)
    T = good.T.copy()
    T[0, 0, 0] = 0.9
    with pytest.raises(MDPError, match=r"T\[0, 0\] sums to"):
        MDP(T, good.R, good.terminal, 0.9)
    T = good.T.copy()
    T[0, 0] = [1.5, -0.5]
    with pytest.raises(MDPError, match="negative"):
        MDP(T, good.R, good.terminal, 0.9)
    R = good.R.copy()
    R[1, 0] = 1.0  # a terminal state that pays
    with pytest.raises(MDPError, match="terminal state 1"):
        MDP(good.T, R, good.terminal, 0.9)
    for gamma in (0.0, -0.5, 1.01, float("nan")):
        with pytest.raises(MDPError, match="gamma"):
            MDP(good.T, good.R, good.terminal, gamma)


# ---------------------------------------------------------------- hand-solved model


@pytest.mark.parametrize("gamma", [0.5, 0.9, 0.95])
def test_solvers_match_the_hand_solution(gamma):
    mdp = stay_or_quit(gamma)
    v0 = max(1.0 / (1.0 - gamma), 5.0)
    expected_q = np.array([[1.0 + gamma * v0, 5.0], [0.0, 0.0]])
    vi = value_iteration(mdp, tol=TOL)
    np.testing.assert_allclose(vi.V, [v0, 0.0], atol=1e-8)
    np.testing.assert_allclose(vi.Q, expected_q, atol=1e-8)
    Q, _ = q_value_iteration(mdp, tol=TOL)
    np.testing.assert_allclose(Q, expected_q, atol=1e-8)
    pi = policy_iteration(mdp)
    assert pi.policy[0] == (0 if 1.0 / (1.0 - gamma) > 5.0 else 1)
    np.testing.assert_allclose(pi.V, [v0, 0.0], atol=1e-12)
    assert greedy_policy(vi.Q)[0] == pi.policy[0]
    assert greedy_policy_from_v(mdp, vi.V)[0] == pi.policy[0]


def test_value_iteration_counts_iterations_and_stops_at_tol():
    # gamma 0.5: V1(0) = max(1, 5) = 5, V2(0) = max(1 + 2.5, 5) = 5, change 0: two backups.
    vi = value_iteration(stay_or_quit(0.5), tol=TOL)
    assert vi.iterations == 2
    # gamma 0.9: V1 = 5, then staying wins and V_k = 10 - 5 * 0.9^(k-1), a change of 0.5 * 0.9^(k-2)
    # at backup k >= 2. Value iteration stops at the first k where that is below tol.
    tol = 1e-3
    k = 2
    while 0.5 * 0.9 ** (k - 2) >= tol:
        k += 1
    vi = value_iteration(stay_or_quit(0.9), tol=tol)
    assert vi.iterations == k
    assert vi.V[0] == pytest.approx(10 - 5 * 0.9 ** (k - 1), abs=1e-12)


def test_value_iteration_raises_when_values_grow_without_bound():
    mdp = stay_or_quit(0.9).with_gamma(1.0)  # staying pays 1 forever at gamma = 1
    with pytest.raises(NotConvergedError, match="after 500 iterations"):
        value_iteration(mdp, max_iters=500)


# ---------------------------------------------------------------- agreement on random MDPs


@PROPERTY
@given(mdps())
def test_value_and_policy_iteration_agree_on_random_mdps(mdp):
    vi = value_iteration(mdp, tol=TOL)
    pi = policy_iteration(mdp)
    assert bellman_residual(mdp, vi.V) < TOL
    bound = mdp.gamma / (1 - mdp.gamma) * TOL + 1e-9
    np.testing.assert_allclose(vi.V, pi.V, atol=bound)
    # Both greedy policies are optimal: their exact values are V*.
    np.testing.assert_allclose(evaluate_policy(mdp, greedy_policy(vi.Q)), pi.V, atol=1e-7)
    Q, _ = q_value_iteration(mdp, tol=TOL)
    np.testing.assert_allclose(Q, vi.Q, atol=1e-7)
    assert (vi.V[mdp.terminal] == 0).all() and (pi.V[mdp.terminal] == 0).all()


@PROPERTY
@given(mdps(gamma_one=True))
def test_value_and_policy_iteration_agree_with_gamma_one(mdp):
    vi = value_iteration(mdp, tol=TOL)
    pi = policy_iteration(mdp)
    assert bellman_residual(mdp, vi.V) < TOL
    np.testing.assert_allclose(vi.V, pi.V, atol=1e-6)


@PROPERTY
@given(st.one_of(mdps(), mdps(gamma_one=True)), st.integers(0, 2**32 - 1))
def test_exact_and_iterative_policy_evaluation_agree(mdp, seed):
    rng = np.random.default_rng(seed)
    stochastic = rng.dirichlet(np.ones(mdp.num_actions), size=mdp.num_states)
    deterministic = rng.integers(mdp.num_actions, size=mdp.num_states)
    for policy in (stochastic, deterministic):
        exact = evaluate_policy(mdp, policy)
        iterative, iterations = iterative_policy_evaluation(mdp, policy, tol=TOL)
        assert iterations >= 1
        np.testing.assert_allclose(exact, iterative, atol=1e-6)
        # The exact solution satisfies V = R_pi + gamma P_pi V on the live states.
        probs = policy_matrix(mdp, policy)
        backed = (probs * q_of_policy(mdp, policy)).sum(axis=1)
        np.testing.assert_allclose(backed[~mdp.terminal], exact[~mdp.terminal], atol=1e-9)


@PROPERTY
@given(mdps(), st.floats(0.0, 1.0))
def test_q_of_an_epsilon_greedy_policy_is_consistent(mdp, epsilon):
    Q_star = value_iteration(mdp, tol=TOL).Q
    probs = epsilon_greedy_policy(Q_star, epsilon)
    np.testing.assert_allclose(probs.sum(axis=1), 1.0)
    q = q_of_policy(mdp, probs)
    # Q^pi(s, a) = R + gamma T V^pi with V^pi(s) = sum_a pi(a|s) Q^pi(s, a): check one backup by hand.
    V = (probs * q).sum(axis=1)
    V[mdp.terminal] = 0.0
    np.testing.assert_allclose(q, mdp.R + mdp.gamma * np.einsum("sat,t->sa", mdp.T, V), atol=1e-9)
    # No policy beats the optimum.
    assert (q <= Q_star + 1e-8).all()


def test_epsilon_greedy_policy_values():
    Q = np.array([[1.0, 3.0, 3.0], [0.0, -1.0, -2.0]])
    np.testing.assert_allclose(epsilon_greedy_policy(Q, 0.0), [[0, 1, 0], [1, 0, 0]])
    np.testing.assert_allclose(epsilon_greedy_policy(Q, 0.3), [[0.1, 0.8, 0.1], [0.8, 0.1, 0.1]])
    np.testing.assert_allclose(epsilon_greedy_policy(Q, 1.0), np.full((2, 3), 1 / 3))
    with pytest.raises(ValueError):
        epsilon_greedy_policy(Q, 1.5)


def test_q_of_the_optimal_policy_is_q_star():
    mdp = GridWorld().to_mdp(0.9)
    vi = value_iteration(mdp, tol=TOL)
    np.testing.assert_allclose(q_of_policy(mdp, greedy_policy(vi.Q)), vi.Q, atol=1e-8)


def test_bellman_residual_of_a_shifted_value():
    mdp = stay_or_quit(0.5)  # V* = [5, 0]
    assert bellman_residual(mdp, np.array([5.0, 0.0])) == 0.0
    # V = [7, 0]: backup = max(1 + 0.5 * 7, 5) = 5, residual |5 - 7| = 2.
    assert bellman_residual(mdp, np.array([7.0, 0.0])) == pytest.approx(2.0)
    # The terminal state's entry is ignored.
    assert bellman_residual(mdp, np.array([5.0, 123.0])) == 0.0


# ---------------------------------------------------------------- gamma = 1 and improper policies


def test_exact_evaluation_rejects_an_improper_policy_with_gamma_one():
    world = GridWorld(noise=0.0, living_reward=-0.04)
    mdp = world.to_mdp(1.0)
    west = np.full(mdp.num_states, 3)  # W from (1,1) hits the edge forever
    with pytest.raises(ImproperPolicyError, match="never reach a terminal state") as err:
        evaluate_policy(mdp, west)
    assert str(world.state_of(1, 1)) in str(err.value)
    # The same policy is fine with discounting: V(1,1) = -0.04 / (1 - 0.9).
    V = evaluate_policy(mdp.with_gamma(0.9), west)
    assert V[world.state_of(1, 1)] == pytest.approx(-0.4)


def test_proper_policy_terminates_everywhere():
    mdp = GridWorld(noise=0.0).to_mdp(1.0)
    policy = proper_policy(mdp)
    # Every state reaches the terminal: the expected number of steps (living reward -1) is finite.
    cost = np.broadcast_to(np.where(mdp.terminal, 0.0, -1.0)[:, None], mdp.R.shape)
    steps = -evaluate_policy(MDP(mdp.T, cost, mdp.terminal, 1.0), policy)
    assert np.isfinite(steps).all() and (steps[~mdp.terminal] >= 1).all()
    # With no way to a terminal state there is no proper policy.
    T = np.zeros((2, 1, 2))
    T[0, 0, 0] = T[1, 0, 1] = 1.0
    with pytest.raises(MDPError, match=r"states \[0\] cannot reach"):
        proper_policy(MDP(T, np.zeros((2, 1)), np.array([False, True]), 1.0))


def test_policy_iteration_with_gamma_one_on_the_deterministic_grid():
    # noise 0, living reward -0.04, gamma 1: the shortest path to +1; (1,1) is 5 steps away.
    world = GridWorld(noise=0.0, living_reward=-0.04)
    pi = policy_iteration(world.to_mdp(1.0))
    assert pi.V[world.state_of(1, 1)] == pytest.approx(1.0 - 5 * 0.04)
    assert pi.V[world.state_of(3, 3)] == pytest.approx(1.0 - 1 * 0.04)


def test_random_mdp_is_valid_and_reproducible():
    a = random_mdp(5, 3, np.random.default_rng(7), num_terminal=2)
    b = random_mdp(5, 3, np.random.default_rng(7), num_terminal=2)
    np.testing.assert_array_equal(a.T, b.T)
    assert a.terminal.tolist() == [False, False, False, True, True]
    assert (a.T[~a.terminal] > 0).all()
    with pytest.raises(ValueError):
        random_mdp(3, 2, np.random.default_rng(0), num_terminal=3)
