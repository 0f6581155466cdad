"""The grid world and chain: hand-checked dynamics, known solutions and the envs (`qfleet plan`: test_plan.py)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from course_facts import AIMA_POLICY, AIMA_U, BERKELEY_V
from hypothesis import given, settings
from hypothesis import strategies as st

from common.envs import exact_model  # and registers the qfleet ids
from common.mdp.gridworld import (
    Chain,
    ChainEnv,
    GridWorld,
    GridWorldEnv,
    LayoutError,
)
from common.mdp.planning import evaluate_policy, greedy_policy, policy_iteration, q_of_policy, value_iteration

N, E, S, W = 0, 1, 2, 3


def transitions(world: GridWorld, mdp, cell, action) -> dict:
    """{next cell (or 'T' for terminal): probability} of one (cell, action)."""
    row = mdp.T[world.state_of(*cell), action]
    return {("T" if s == world.terminal_state else world.cell_of(s)): p for s, p in enumerate(row) if p > 0}


# ---------------------------------------------------------------- the model


def test_default_layout_states():
    world = GridWorld()
    assert (world.width, world.height) == (4, 3)
    assert world.num_states == 12 and world.terminal_state == 11 and world.num_actions == 4
    assert world.cell_of(world.start_state) == (1, 1)
    assert world.cells[0] == (1, 1) and (2, 2) not in world.cells and len(world.cells) == 11
    for s in range(11):
        assert world.state_of(*world.cell_of(s)) == s
    assert {world.cell_of(s): r for s, r in world.exits.items()} == {(4, 3): 1.0, (4, 2): -1.0}
    with pytest.raises(KeyError, match="wall"):
        world.state_of(2, 2)
    with pytest.raises(KeyError):
        world.state_of(5, 1)


@pytest.mark.parametrize(
    "cell, action, expected",
    [
        # Intended 0.8, each side 0.1; into an edge or the wall: stay.
        ((1, 1), N, {(1, 2): 0.8, (1, 1): 0.1, (2, 1): 0.1}),  # W side hits the edge
        ((1, 1), E, {(2, 1): 0.8, (1, 2): 0.1, (1, 1): 0.1}),  # S side hits the edge
        ((1, 1), S, {(1, 1): 0.9, (2, 1): 0.1}),  # S and W both off the grid
        ((1, 1), W, {(1, 1): 0.9, (1, 2): 0.1}),
        ((2, 1), N, {(2, 1): 0.8, (1, 1): 0.1, (3, 1): 0.1}),  # into the wall
        ((1, 2), E, {(1, 2): 0.8, (1, 3): 0.1, (1, 1): 0.1}),  # into the wall
        ((3, 2), W, {(3, 2): 0.8, (3, 3): 0.1, (3, 1): 0.1}),  # into the wall
        ((3, 2), E, {(4, 2): 0.8, (3, 3): 0.1, (3, 1): 0.1}),  # onto the -1 exit cell (not yet terminal)
        ((3, 3), E, {(4, 3): 0.8, (3, 3): 0.1, (3, 2): 0.1}),  # N side off the top
        ((4, 1), N, {(4, 2): 0.8, (4, 1): 0.1, (3, 1): 0.1}),  # E side off the right
        ((2, 3), S, {(2, 3): 0.8, (3, 3): 0.1, (1, 3): 0.1}),  # down into the wall
    ],
)
def test_hand_checked_transitions(cell, action, expected):
    world = GridWorld(living_reward=-0.1)
    mdp = world.to_mdp(0.9)
    got = transitions(world, mdp, cell, action)
    assert got.keys() == expected.keys()
    for k, p in expected.items():
        assert got[k] == pytest.approx(p)
    assert mdp.R[world.state_of(*cell), action] == pytest.approx(-0.1)


def test_exit_cells_and_terminal_state():
    world = GridWorld(living_reward=-0.1)
    mdp = world.to_mdp(0.9)
    for cell, reward in (((4, 3), 1.0), ((4, 2), -1.0)):
        s = world.state_of(*cell)
        assert not mdp.terminal[s]
        for a in range(4):
            assert transitions(world, mdp, cell, a) == {"T": 1.0}
            assert mdp.R[s, a] == reward
    t = world.terminal_state
    assert mdp.terminal.tolist() == [False] * 11 + [True]
    assert (mdp.T[t, :, t] == 1).all() and (mdp.R[t] == 0).all()


@settings(max_examples=30, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(-2.0, 2.0))
def test_transition_rows_sum_to_one(noise, living_reward):
    mdp = GridWorld(noise=noise, living_reward=living_reward).to_mdp(0.9)
    np.testing.assert_allclose(mdp.T.sum(axis=2), 1.0, atol=1e-12)
    assert (mdp.T >= 0).all()


def test_noise_zero_is_deterministic_and_noise_one_only_slips():
    world = GridWorld(noise=0.0)
    assert transitions(world, world.to_mdp(0.9), (1, 1), N) == {(1, 2): 1.0}
    world = GridWorld(noise=1.0)
    assert transitions(world, world.to_mdp(0.9), (1, 1), N) == {(1, 1): 0.5, (2, 1): 0.5}


def test_bad_noise_is_rejected():
    for noise in (-0.1, 1.1):
        with pytest.raises(ValueError, match="noise"):
            GridWorld(noise=noise)


def test_custom_layouts():
    # A corridor: S then a free cell then an exit paying 10.
    world = GridWorld(noise=0.0, living_reward=-1.0, layout=["S . 10"])
    assert world.num_states == 4 and world.exits == {2: 10.0}
    V = value_iteration(world.to_mdp(1.0)).V
    np.testing.assert_allclose(V[:3], [8.0, 9.0, 10.0])  # two -1 steps, then the exit
    # Two rows: the top row is given first.
    world = GridWorld(layout=["5 .", "S #"])
    assert world.cell_of(world.start_state) == (1, 1)
    assert world.exits == {world.state_of(1, 2): 5.0}
    with pytest.raises(LayoutError, match="2 cells"):
        GridWorld(layout=["S . 1", ". ."])
    with pytest.raises(LayoutError, match="exactly one start"):
        GridWorld(layout=[". . 1"])
    with pytest.raises(LayoutError, match="exactly one start"):
        GridWorld(layout=["S S 1"])
    with pytest.raises(LayoutError, match="'x' is not"):
        GridWorld(layout=["S x 1"])
    with pytest.raises(LayoutError, match="at least one exit"):
        GridWorld(layout=["S . ."])


# ---------------------------------------------------------------- known solutions


def test_value_iteration_reproduces_the_course_values():
    world = GridWorld()
    vi = value_iteration(world.to_mdp(0.9), tol=1e-10)
    assert {c: round(float(vi.V[world.state_of(*c)]), 2) for c in BERKELEY_V} == BERKELEY_V
    V = {c: vi.V[world.state_of(*c)] for c in world.cells}
    # Hand-written Bellman equations of the optimal actions (0.9 discount, 0.8 / 0.1 / 0.1):
    # (3,3) E: 0.8 -> (4,3) [worth 1], 0.1 N -> stays, 0.1 S -> (3,2).
    assert V[3, 3] == pytest.approx(0.9 * (0.8 * 1.0 + 0.1 * V[3, 3] + 0.1 * V[3, 2]), abs=1e-9)
    # (1,1) N: 0.8 -> (1,2), 0.1 W -> stays, 0.1 E -> (2,1).
    assert V[1, 1] == pytest.approx(0.9 * (0.8 * V[1, 2] + 0.1 * V[1, 1] + 0.1 * V[2, 1]), abs=1e-9)
    # (3,2) N (not E towards -1): 0.8 -> (3,3), 0.1 W -> wall, stays, 0.1 E -> (4,2) [worth -1].
    assert V[3, 2] == pytest.approx(0.9 * (0.8 * V[3, 3] + 0.1 * V[3, 2] + 0.1 * -1.0), abs=1e-9)
    # Solving those two-state equations for (3,3) and (3,2) directly:
    a = np.array([[1 - 0.09, -0.09], [-0.72, 1 - 0.09]])
    v33, v32 = np.linalg.solve(a, [0.72, -0.09])
    assert V[3, 3] == pytest.approx(v33, abs=1e-9) and V[3, 2] == pytest.approx(v32, abs=1e-9)


def test_policy_iteration_agrees_with_value_iteration_on_the_grid():
    for gamma, living_reward, noise in ((0.9, 0.0, 0.2), (0.99, -0.01, 0.2), (1.0, -0.04, 0.2), (0.5, 0.0, 0.4)):
        mdp = GridWorld(noise=noise, living_reward=living_reward).to_mdp(gamma)
        vi = value_iteration(mdp, tol=1e-10)
        pi = policy_iteration(mdp)
        np.testing.assert_allclose(vi.V, pi.V, atol=1e-8)
        live = ~mdp.terminal
        assert (greedy_policy(vi.Q)[live] == pi.policy[live]).all()


def test_gamma_one_living_penalty_gives_the_classic_policy():
    world = GridWorld(living_reward=-0.04)
    mdp = world.to_mdp(1.0)
    names = "NESW"
    expected = np.zeros(mdp.num_states, dtype=np.int64)
    for cell, a in AIMA_POLICY.items():
        expected[world.state_of(*cell)] = names.index(a)
    # The published policy, evaluated exactly, has the published utilities ...
    V = evaluate_policy(mdp, expected)
    assert {c: round(float(V[world.state_of(*c)]), 3) for c in AIMA_U} == AIMA_U
    # ... and every other action is worse by more than 1e-3 everywhere: it is the unique optimum.
    Q = q_of_policy(mdp, expected)
    for cell in AIMA_POLICY:
        s = world.state_of(*cell)
        others = np.delete(Q[s], expected[s])
        assert (others < Q[s, expected[s]] - 1e-3).all(), cell
    # Both solvers find it.
    for policy in (greedy_policy(value_iteration(mdp).Q), policy_iteration(mdp).policy):
        assert {c: names[policy[world.state_of(*c)]] for c in AIMA_POLICY} == AIMA_POLICY


# ---------------------------------------------------------------- the env


def test_env_spaces_reset_and_one_hot_observations():
    env = GridWorldEnv()
    assert env.observation_space == gym.spaces.Box(0.0, 1.0, (12,), np.float32)
    assert env.action_space == gym.spaces.Discrete(4)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (12,)
    assert obs.sum() == 1 and obs[0] == 1 and info["state"] == 0  # (1,1)
    obs, info = env.reset(options={"cell": (3, 2)})
    assert info["state"] == env.grid.state_of(3, 2) and obs[info["state"]] == 1
    with pytest.raises(KeyError):
        env.reset(options={"cell": (2, 2)})
    with pytest.raises(ValueError):
        env.reset(options={"state": 11})  # the terminal state


def test_env_exit_step_terminates_with_the_exit_reward():
    env = GridWorldEnv(living_reward=-0.5)
    env.reset(seed=1, options={"cell": (4, 2)})
    obs, reward, terminated, truncated, info = env.step(W)
    assert (reward, terminated, truncated) == (-1.0, True, False)
    assert obs[11] == 1 and info["state"] == 11
    with pytest.raises(RuntimeError, match="reset"):
        env.step(N)
    env.reset(options={"cell": (1, 1)})
    _, reward, terminated, _, _ = env.step(N)
    assert (reward, terminated) == (-0.5, False)


def test_env_samples_the_mdp_transition_frequencies():
    env = GridWorldEnv(noise=0.3, living_reward=-0.2)  # 0.7 / 0.15 / 0.15
    mdp = env.exact_mdp(0.9)
    n = 3000
    env.reset(seed=123)
    worst = 0.0
    for s in range(11):
        for a in range(4):
            counts = np.zeros(12)
            for _ in range(n):
                env.reset(options={"state": s})
                _, reward, _, _, info = env.step(a)
                counts[info["state"]] += 1
                assert reward == pytest.approx(mdp.R[s, a])  # deterministic per (s, a) here
            assert set(np.flatnonzero(counts)) <= set(np.flatnonzero(mdp.T[s, a]))
            worst = max(worst, float(np.abs(counts / n - mdp.T[s, a]).max()))
    # Binomial sd <= sqrt(0.25 / 3000) = 0.009; 0.04 is more than 4 sd.
    assert worst < 0.04


def test_registered_env_takes_kwargs_and_truncates_at_100_steps():
    env = gym.make("qfleet/GridWorld-v0", noise=0.0, living_reward=-1.0)
    env.reset(seed=0)
    total, steps = 0.0, 0
    while True:
        _, reward, terminated, truncated, _ = env.step(W)  # into the left edge forever
        total += reward
        steps += 1
        if terminated or truncated:
            break
    assert (steps, terminated, truncated, total) == (100, False, True, -100.0)
    env.close()


def test_all_observations_and_q_error():
    env = GridWorldEnv()
    obs, states = env.all_observations()
    assert obs.shape == (11, 12) and states.tolist() == list(range(11))
    np.testing.assert_array_equal(obs, np.eye(12, dtype=np.float32)[:11])
    model = env.exact_model(0.9)
    q_star = value_iteration(env.exact_mdp(0.9)).Q
    lookup = lambda o: q_star[np.argmax(o, axis=1)]
    assert model.q_error(lookup) == pytest.approx(0.0, abs=1e-9)
    bumped = lambda o: lookup(o) + np.where(np.argmax(o, axis=1)[:, None] == 4, 0.3, 0.0)
    assert model.q_error(bumped) == pytest.approx(0.3)
    with pytest.raises(ValueError, match="shape"):
        model.q_error(lambda o: np.zeros((11, 3)))
    # Greedy optimality: Q* itself passes; picking W at (1,1) (optimal: N) fails; exit cells never matter.
    assert model.greedy_is_optimal(lookup)
    s11 = env.grid.state_of(1, 1)
    wrong = lambda o: lookup(o) + np.where(np.argmax(o, axis=1)[:, None] == s11, [0, 0, 0, 5.0], 0.0)
    assert not model.greedy_is_optimal(wrong)
    exits = [env.grid.state_of(4, 3), env.grid.state_of(4, 2)]
    exit_w = lambda o: lookup(o) + np.where(np.isin(np.argmax(o, axis=1), exits)[:, None], [0, 0, 0, 5.0], 0.0)
    assert model.greedy_is_optimal(exit_w)
    # The same model through the env id, kwargs included.
    by_id = exact_model("qfleet/GridWorld-v0", {"noise": 0.1}, 0.9)
    np.testing.assert_allclose(by_id.q_star, value_iteration(GridWorld(noise=0.1).to_mdp(0.9)).Q)
    with pytest.raises(ValueError, match="no exact model"):
        exact_model("CartPole-v1", {}, 0.9)


def test_format_values_and_policy():
    world = GridWorld()
    vi = value_iteration(world.to_mdp(0.9))
    assert world.format_values(vi.V).splitlines() == [
        "+0.64  +0.74  +0.85  +1.00",
        "+0.57      #  +0.57  -1.00",
        "+0.49  +0.43  +0.48  +0.28",
    ]
    assert world.format_policy(greedy_policy(vi.Q)).splitlines() == [
        " E   E   E  +1",
        " N   #   N  -1",
        " N   W   N   W",
    ]


# ---------------------------------------------------------------- the chain


def test_chain_exact_values_by_hand():
    gamma, length, small, large = 0.9, 6, 0.05, 10.0
    chain = Chain(length=length, small_reward=small, large_reward=large)
    vi = value_iteration(chain.to_mdp(gamma), tol=1e-12)
    # Walking right from i takes length - i steps, the last one paying `large`.
    right = np.array([gamma ** (length - 1 - i) * large for i in range(length)])
    np.testing.assert_allclose(vi.Q[:length, 1], right, atol=1e-9)
    np.testing.assert_allclose(vi.Q[:length, 0], small + gamma * right[0], atol=1e-9)
    assert (greedy_policy(vi.Q)[:length] == 1).all()
    # A large enough small reward makes looping back optimal: V(0) = small / (1 - gamma).
    looping = value_iteration(Chain(length=length, small_reward=2.0).to_mdp(gamma), tol=1e-12)
    assert looping.V[0] == pytest.approx(2.0 / (1 - gamma))


def test_chain_env_dynamics_and_slip():
    env = ChainEnv(length=3, small_reward=0.5, large_reward=7.0)
    assert env.observation_space.shape == (4,) and env.action_space.n == 2
    obs, _ = env.reset(seed=0)
    assert obs.tolist() == [1, 0, 0, 0]
    for expected in (1, 2):
        _, r, term, _, info = env.step(1)
        assert (info["state"], r, term) == (expected, 0.0, False)
    _, r, term, _, info = env.step(1)
    assert (info["state"], r, term) == (3, 7.0, True)
    env.reset(options={"state": 2})
    _, r, term, _, info = env.step(0)
    assert (info["state"], r, term) == (0, 0.5, False)
    # With slip 0.25, "right" from 0 goes back (reward 0.5) a quarter of the time.
    env = ChainEnv(length=3, small_reward=0.5, slip=0.25)
    env.reset(seed=3)
    backs = 0
    for _ in range(4000):
        env.reset(options={"state": 0})
        _, r, _, _, info = env.step(1)
        backs += info["state"] == 0
        assert r == (0.5 if info["state"] == 0 else 0.0)
    assert abs(backs / 4000 - 0.25) < 0.03
    mdp = env.exact_mdp(0.9)
    assert mdp.T[0, 1, 0] == 0.25 and mdp.R[0, 1] == pytest.approx(0.25 * 0.5)
    registered = gym.make("qfleet/Chain-v0", length=4)
    assert registered.observation_space.shape == (5,) and registered.unwrapped.chain.length == 4
