"""`qfleet tabular`: each learner's table against the exact answer it converges to, recomputed here.

The two default runs (q-learning and sarsa on the grid world, 50,000
episodes, about 3 s each) check the bound the README and --help state.
"""

from __future__ import annotations

import io
import json

import gymnasium as gym
import numpy as np
import pytest
from cli_runner import run_command

from common.mdp.gridworld import GridWorld
from common.mdp.planning import (
    MDP,
    epsilon_greedy_policy,
    evaluate_policy,
    greedy_policy,
    q_of_policy,
    value_iteration,
)
from common.mdp.tabular import MDPEnv
from common.mdp.toy_text import transition_table_mdp
from deploy.cli.tabular import (
    DEFAULT_BOUND,
    DEFAULT_EPISODES,
    Progress,
    add_tabular_parser,
)

GRID = GridWorld(noise=0.2, living_reward=0.0)  # the command's default world (plan's too)


def run_cli(capsys, *argv):
    return run_command(capsys, add_tabular_parser, "tabular", *argv)


def run_json(capsys, *argv) -> dict:
    code, out, err = run_cli(capsys, *argv, "--json")
    assert code == 0 and err == "", err
    return json.loads(out)


def grid_table(result: dict, key: str = "Q") -> np.ndarray:
    """The JSON's "col,row"-keyed table as an array over the world's states (the terminal state: 0)."""
    width = 4 if key == "Q" else None
    table = np.zeros((GRID.num_states, width) if width else GRID.num_states)
    assert set(result[key]) == {f"{c},{r}" for c, r in GRID.cells}
    for s, (c, r) in enumerate(GRID.cells):
        table[s] = result[key][f"{c},{r}"]
    return table


def live_max(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b)[:-1].max())  # the grid world's terminal state is the last


def test_q_learning_defaults_land_within_the_stated_bound(capsys):
    result = run_json(capsys, "gridworld", "--algo", "q-learning")
    assert result["episodes"] == DEFAULT_EPISODES and result["steps"] > DEFAULT_EPISODES
    assert (result["gamma"], result["epsilon"], result["living_reward"], result["noise"]) == (0.9, 0.5, 0.0, 0.2)
    q_star = value_iteration(GRID.to_mdp(0.9), tol=1e-12).Q
    Q = grid_table(result)
    assert result["distance_to_q_star"] == pytest.approx(live_max(Q, q_star), abs=1e-9)
    assert result["distance_to_q_star"] < DEFAULT_BOUND and result["fixed_point"] == "q_star"
    assert result["states_left_out"] == []
    assert result["greedy_suboptimal_states"] == 0
    assert result["actions"] == ["N", "E", "S", "W"]


def test_sarsa_defaults_land_near_the_epsilon_greedy_fixed_point_not_q_star(capsys):
    result = run_json(capsys, "gridworld", "--algo", "sarsa")
    mdp = GRID.to_mdp(0.9)
    # SARSA's fixed point, computed here another way: iterate Q <- Q of the epsilon-greedy policy of Q.
    q_eps = np.zeros((mdp.num_states, 4))
    for _ in range(100):
        q_eps = q_of_policy(mdp, epsilon_greedy_policy(q_eps, 0.5))
    Q = grid_table(result)
    assert result["distance_to_q_eps_greedy"] == pytest.approx(live_max(Q, q_eps), abs=1e-8)
    assert result["distance_to_q_eps_greedy"] < DEFAULT_BOUND and result["fixed_point"] == "q_eps_greedy"
    q_star = value_iteration(mdp, tol=1e-12).Q
    assert result["distance_to_q_star"] == pytest.approx(live_max(Q, q_star), abs=1e-9)
    assert result["distance_to_q_star"] > 0.3  # it learned the exploring policy's values, not the optimum's


def test_text_shows_the_4x3_layout_and_both_sarsa_distances(capsys):
    code, out, err = run_cli(capsys, "gridworld", "--algo", "sarsa", "--episodes", "2000", "--epsilon", "0.2")
    assert code == 0 and err == ""
    lines = out.splitlines()
    for name in ("Q(s, N):", "Q(s, E):", "Q(s, S):", "Q(s, W):", "max_a Q:", "greedy policy:"):
        grid = lines[lines.index(name) + 1 : lines.index(name) + 4]
        assert len(grid) == 3 and grid[1].split()[1] == "#"  # the wall at (2,2)
        assert all(len(row.split()) == 4 for row in grid)
    assert lines[lines.index("greedy policy:") + 1].split()[-1] == "+1"
    assert any(l.startswith("max |Q - Q*|    = ") and "not what SARSA converges to" in l for l in lines)
    assert any(l.startswith("max |Q - Q^eps| = ") and "best 0.2-greedy policy" in l for l in lines)


# gamma 1 with the AIMA world's living reward -0.04: with 0 every policy that
# ever reaches +1 ties, and the greedy one may wander for a long time.
@pytest.mark.parametrize("policy, gamma, living", [("random", 0.9, 0.0), ("optimal", 1.0, -0.04)])
def test_td0_against_the_exact_value_of_its_policy(capsys, policy, gamma, living):
    result = run_json(
        capsys,
        "gridworld",
        "--algo",
        "td0",
        "--policy",
        policy,
        "--episodes",
        "3000",
        "--gamma",
        str(gamma),
        "--living-reward",
        str(living),
    )
    mdp = GridWorld(noise=0.2, living_reward=living).to_mdp(gamma)
    probs = (
        np.full((mdp.num_states, 4), 0.25) if policy == "random" else np.eye(4)[greedy_policy(value_iteration(mdp).Q)]
    )
    v_pi = evaluate_policy(mdp, probs)
    V = grid_table(result, "V")
    assert result["distance_to_v_pi"] == pytest.approx(live_max(V, v_pi), abs=1e-9)
    assert result["distance_to_v_pi"] < 0.1 and result["fixed_point"] == "v_pi" and "epsilon" not in result


def test_linear_q_with_one_hot_features_learns_q_star(capsys):
    result = run_json(capsys, "gridworld", "--algo", "linear-q", "--episodes", "10000")
    q_star = value_iteration(GRID.to_mdp(0.9), tol=1e-12).Q
    assert result["distance_to_q_star"] == pytest.approx(live_max(grid_table(result), q_star), abs=1e-9)
    assert result["distance_to_q_star"] < 0.1


def test_frozen_lake_is_measured_against_its_transition_table(capsys):
    result = run_json(capsys, "FrozenLake-v1", "--algo", "q-learning", "--episodes", "5000", "--seed", "1")
    assert result["exact_model"] is True and set(result["Q"]) == {str(s) for s in range(16)}
    q_star = value_iteration(transition_table_mdp(gym.make("FrozenLake-v1").unwrapped.P, 0.9), tol=1e-12).Q[:16]
    Q = np.array([result["Q"][str(s)] for s in range(16)])
    # Holes and the goal end the episode: no step is taken from them, nothing learned, left out of the distance.
    ends = [5, 7, 11, 12, 15]
    assert result["states_left_out"] == [str(s) for s in ends] and (Q[ends] == 0).all()
    others = [s for s in range(16) if s not in ends]
    assert result["distance_to_q_star"] == pytest.approx(np.abs(Q - q_star)[others].max(), abs=1e-9)
    assert result["distance_to_q_star"] < 0.1


NO_MODEL_ID = "qfleet-test/NoModel-v0"


@pytest.fixture
def no_model_env() -> str:
    """A registered env with Discrete observations and no transition table: 0 -a0-> 1 -> end pays 2, 0 -a1-> end pays 1."""
    if NO_MODEL_ID not in gym.registry:
        T = np.zeros((3, 2, 3))
        T[0, 0, 1] = T[0, 1, 2] = T[1, :, 2] = T[2, :, 2] = 1.0
        mdp = MDP(T, np.array([[0.0, 1.0], [2.0, 2.0], [0.0, 0.0]]), np.array([False, False, True]), 1.0)
        gym.register(NO_MODEL_ID, entry_point=lambda: MDPEnv(mdp))
    return NO_MODEL_ID


def test_an_env_without_a_model_prints_its_table_and_says_so(capsys, no_model_env):
    code, out, err = run_cli(capsys, NO_MODEL_ID, "--algo", "q-learning", "--episodes", "500", "--gamma", "1")
    assert code == 0 and err == ""
    lines = out.splitlines()
    header = next(i for i, l in enumerate(lines) if l.split()[:1] == ["state"])
    assert lines[header].split() == ["state", "Q(s,0)", "Q(s,1)", "max_a", "Q", "greedy"]
    row0, row1 = lines[header + 1].split(), lines[header + 2].split()
    assert row0[0] == "0" and row1[0] == "1"
    assert float(row0[1]) == pytest.approx(2.0, abs=0.01) and float(row0[2]) == pytest.approx(1.0, abs=0.01)
    assert row0[-1] == "0"  # greedy: the longer way, which pays 2
    assert lines[-1].startswith("no exact model: the env exposes no transition table")
    result = run_json(capsys, NO_MODEL_ID, "--algo", "q-learning", "--episodes", "500", "--gamma", "1")
    assert result["exact_model"] is False and not any(k.startswith("distance") for k in result)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["NoSuchEnv-v9", "--algo", "q-learning"], "unknown env 'NoSuchEnv-v9'"),
        (["CartPole-v1", "--algo", "q-learning"], "CartPole-v1: observation space Box(4,) is not Discrete"),
        (["qfleet/GridWorld-v0", "--algo", "sarsa"], "for the grid world use 'gridworld'"),
        (["gridworld", "--algo", "q-learning", "--alpha", "0"], "--alpha must be in (0, 1]"),
        (["gridworld", "--algo", "q-learning", "--alpha", "1.01"], "--alpha must be in (0, 1]"),
        (["gridworld", "--algo", "sarsa", "--epsilon", "-0.1"], "--epsilon must be in [0, 1]"),
        (["gridworld", "--algo", "sarsa", "--epsilon", "nan"], "--epsilon must be in [0, 1]"),
        (["gridworld", "--algo", "q-learning", "--episodes", "0"], "--episodes must be >= 1"),
        (["gridworld", "--algo", "q-learning", "--gamma", "0"], "--gamma must be in (0, 1]"),
        (["gridworld", "--algo", "q-learning", "--noise", "1.5"], "--noise must be in [0, 1]"),
        (["gridworld", "--algo", "td0", "--epsilon", "0.1"], "--epsilon applies to q-learning, sarsa and linear-q"),
        (["gridworld", "--algo", "sarsa", "--policy", "random"], "--policy applies to td0"),
        (["FrozenLake-v1", "--algo", "sarsa", "--living-reward", "-1"], "--living-reward applies to gridworld only"),
        ([NO_MODEL_ID, "--algo", "td0", "--policy", "optimal"], "--policy optimal needs an exact model"),
    ],
)
def test_bad_input_exits_2_with_one_line(capsys, no_model_env, argv, message):
    code, out, err = run_cli(capsys, *argv)
    assert code == 2 and out == ""
    assert len(err.splitlines()) == 1 and err.startswith("qfleet tabular: ") and message in err, err


def test_gamma_one_with_a_positive_living_reward_has_no_exact_answer(capsys):
    code, out, err = run_cli(capsys, "gridworld", "--algo", "q-learning", "--gamma", "1", "--living-reward", "0.1")
    assert code == 2 and out == "" and err.startswith("qfleet tabular: no finite exact answer at gamma=1")


# ---------------------------------------------------------------- progress


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def one_step_episodes():
    T = np.zeros((2, 1, 2))
    T[:, 0, 1] = 1.0
    return MDPEnv(MDP(T, np.array([[1.0], [0.0]]), np.array([False, True]), 0.9))


def test_progress_is_one_live_line_on_a_terminal_after_a_second():
    stream, clock = FakeTerminal(), Clock()
    env = Progress(one_step_episodes(), "q-learning", episodes=100, stream=stream, clock=clock)
    env.reset(seed=0)
    env.step(0)
    assert stream.getvalue() == ""  # the first second: nothing
    clock.now = 1.5
    env.reset()
    env.step(0)
    assert stream.getvalue() == "\r\x1b[2K[   1.5s] q-learning  episodes         2 / 100  steps           2"
    env.reset()
    env.step(0)  # within PROGRESS_PERIOD_S of the last line: not redrawn
    assert stream.getvalue().count("\r") == 1
    assert env.done() == 1.5 and stream.getvalue().endswith("\r\x1b[2K")  # the line is cleared at the end
    assert (env.episodes, env.steps) == (3, 3)


def test_no_progress_when_not_a_terminal():
    stream, clock = io.StringIO(), Clock()
    env = Progress(one_step_episodes(), "sarsa", episodes=10, stream=stream, clock=clock)
    env.reset(seed=0)
    clock.now = 5.0
    env.step(0)
    env.done()
    assert stream.getvalue() == ""


def test_plan_tabular_and_the_gridworld_configs_share_one_world():
    from deploy.cli.main import build_parser
    from deploy.cli.tabular import DEFAULT_LIVING_REWARD, DEFAULT_NOISE

    plan = build_parser().parse_args(["plan", "gridworld"])
    assert (plan.living_reward, plan.noise) == (DEFAULT_LIVING_REWARD, DEFAULT_NOISE) == (0.0, 0.2)
    from common.config import load

    for name in ("gridworld", "gridworld-pixels"):
        kwargs = load(f"deploy/configs/{name}.toml", []).env.kwargs
        assert kwargs.get("living_reward", 0.0) == DEFAULT_LIVING_REWARD and kwargs.get("noise", 0.2) == DEFAULT_NOISE
