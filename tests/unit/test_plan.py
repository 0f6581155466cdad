"""`qfleet plan`: its output is the exact solution (or the exact value of the given policy), and bad input exits 2."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cli_runner import run_command
from course_facts import AIMA_POLICY  # Russell & Norvig's optimal policy (gamma 1, living reward -0.04)

from common.mdp.gridworld import GridWorld
from common.mdp.planning import evaluate_policy, greedy_policy, iterative_policy_evaluation, value_iteration
from deploy.cli.plan import add_plan_parser, parse_policy, policy_cells


def run_plan(capsys, *argv):
    return run_command(capsys, add_plan_parser, "plan", *argv)


def test_plan_json_equals_value_iteration(capsys):
    code, out, err = run_plan(capsys, "gridworld", "--gamma", "0.9", "--json")
    assert code == 0 and err == ""
    result = json.loads(out)  # exactly one JSON object
    assert set(result) == {"algo", "values", "policy", "iterations"} and result["algo"] == "value-iteration"
    world = GridWorld()
    vi = value_iteration(world.to_mdp(0.9), tol=1e-10)
    policy = greedy_policy(vi.Q)
    assert result["iterations"] == vi.iterations
    assert set(result["values"]) == {f"{c},{r}" for c, r in world.cells} and "2,2" not in result["values"]
    for s, (c, r) in enumerate(world.cells):
        assert result["values"][f"{c},{r}"] == pytest.approx(vi.V[s], abs=1e-12)
        assert result["policy"][f"{c},{r}"] == ("exit" if world.is_exit(s) else "NESW"[policy[s]])
    assert result["values"]["4,3"] == 1.0 and result["values"]["4,2"] == -1.0
    assert round(result["values"]["1,1"], 2) == 0.49


def test_policy_iteration_agrees(capsys):
    _, out, _ = run_plan(capsys, "gridworld", "--gamma", "0.9", "--json")
    by_value = json.loads(out)
    code, out, _ = run_plan(capsys, "gridworld", "--gamma", "0.9", "--algo", "policy-iteration", "--json")
    by_policy = json.loads(out)
    assert code == 0 and by_policy["policy"] == by_value["policy"] and by_policy["algo"] == "policy-iteration"
    for k, v in by_value["values"].items():
        assert by_policy["values"][k] == pytest.approx(v, abs=1e-8)


def test_plan_gamma_one_living_penalty(capsys):
    code, out, _ = run_plan(capsys, "gridworld", "--gamma", "1.0", "--living-reward", "-0.04", "--json")
    assert code == 0
    result = json.loads(out)
    assert {k: v for k, v in result["policy"].items() if v != "exit"} == {
        f"{c},{r}": a for (c, r), a in AIMA_POLICY.items()
    }
    assert result["policy"]["4,3"] == result["policy"]["4,2"] == "exit"
    assert round(result["values"]["1,1"], 3) == 0.705


def test_plan_text_output(capsys):
    code, out, _ = run_plan(capsys, "gridworld")
    assert code == 0
    lines = out.splitlines()
    values_at, policy_at = lines.index("values:"), lines.index("policy:")
    assert lines[values_at + 1 : values_at + 4] == [
        "+0.64  +0.74  +0.85  +1.00",
        "+0.57      #  +0.57  -1.00",
        "+0.49  +0.43  +0.48  +0.28",
    ]
    assert lines[policy_at + 1 : policy_at + 4] == [" E   E   E  +1", " N   #   N  -1", " N   W   N   W"]
    assert lines[-1].startswith("value iteration: ") and lines[-1].endswith(" iterations")


# ---------------------------------------------------------------- policy evaluation


def test_policy_evaluation_of_the_random_policy_is_its_exact_value(capsys):
    code, out, err = run_plan(capsys, "gridworld", "--algo", "policy-evaluation", "--json")
    assert code == 0 and err == ""
    result = json.loads(out)
    assert set(result) == {"algo", "values", "policy"}  # an exact solve: no iteration count
    world = GridWorld()
    mdp = world.to_mdp(0.9)
    # Checked against the other method: sweeps of the Bellman expectation backup.
    V, _ = iterative_policy_evaluation(mdp, np.full((mdp.num_states, 4), 0.25), tol=1e-12)
    for s, (c, r) in enumerate(world.cells):
        assert result["values"][f"{c},{r}"] == pytest.approx(V[s], abs=1e-9)
        assert result["policy"][f"{c},{r}"] == ("exit" if world.is_exit(s) else "random")
    # The random walk loses value: far below the optimum everywhere but the exits.
    assert result["values"]["1,1"] < 0.0


def test_policy_evaluation_of_a_policy_string(capsys):
    # Every cell heads West: the values of that (bad) policy, and the text shows the policy's grid.
    code, out, _ = run_plan(capsys, "gridworld", "--algo", "policy-evaluation", "--policy", "WWW/WW/WWWW", "--json")
    assert code == 0
    result = json.loads(out)
    world = GridWorld()
    expected = evaluate_policy(world.to_mdp(0.9), np.full(world.num_states, 3))
    for s, (c, r) in enumerate(world.cells):
        assert result["values"][f"{c},{r}"] == pytest.approx(expected[s], abs=1e-12)
    assert result["policy"]["1,1"] == "W"
    code, out, _ = run_plan(capsys, "gridworld", "--algo", "policy-evaluation", "--policy", "EEE/NN/NWNW")
    lines = out.splitlines()
    assert code == 0 and lines[-1].startswith("policy evaluation: exact")
    policy_at = lines.index("policy:")
    assert lines[policy_at + 1 : policy_at + 4] == [" E   E   E  +1", " N   #   N  -1", " N   W   N   W"]
    # That string is the optimal policy: its values are V* (value iteration's, to its tolerance).
    values_at = lines.index("values:")
    assert lines[values_at + 3] == "+0.49  +0.43  +0.48  +0.28"


def test_policy_evaluation_of_the_optimal_policy_is_v_star(capsys):
    _, out, _ = run_plan(
        capsys, "gridworld", "--algo", "policy-evaluation", "--policy", "optimal", "--gamma", "0.8", "--json"
    )
    result = json.loads(out)
    world = GridWorld()
    vi = value_iteration(world.to_mdp(0.8), tol=1e-12)
    for s, (c, r) in enumerate(world.cells):
        assert result["values"][f"{c},{r}"] == pytest.approx(vi.V[s], abs=1e-9)


def test_policy_string_order_is_the_printed_grid():
    world = GridWorld()
    assert [world.cell_of(s) for s in policy_cells(world)] == [
        (1, 3),
        (2, 3),
        (3, 3),
        (1, 2),
        (3, 2),
        (1, 1),
        (2, 1),
        (3, 1),
        (4, 1),
    ]
    policy = parse_policy(world, "ees/n n/wwww")  # case, spaces and '/' do not matter
    assert policy[world.state_of(3, 3)] == 2 and policy[world.state_of(3, 2)] == 0 and policy[world.state_of(4, 1)] == 3


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "argv, message",
    [
        *((["--gamma", gamma], "--gamma must be in (0, 1]") for gamma in ("0", "1.5", "nan")),
        *((["--noise", noise], "--noise must be in [0, 1]") for noise in ("-0.1", "2")),
        (["--gamma", "1", "--living-reward", "0.1", "--algo", "policy-iteration"], "no finite solution"),
        (["--policy", "random"], "--policy applies to --algo policy-evaluation"),
        *((["--algo", "policy-evaluation", "--policy", p], "9 letters of N/E/S/W") for p in ("EEE", "EEE/NN/NWNX")),
        # Heading into the west wall forever, without noise, never reaches an exit: no value at gamma 1.
        (
            ["--algo", "policy-evaluation", "--policy", "WWW/WW/WWWW", "--gamma", "1", "--noise", "0"],
            "never reach a terminal state",
        ),
    ],
)
def test_plan_bad_arguments_exit_2(capsys, argv, message):
    code, out, err = run_plan(capsys, "gridworld", *argv, "--json")
    assert code == 2 and out == "" and message in err
    assert len(err.splitlines()) == 1 and err.startswith("qfleet plan: ")


def test_plan_unknown_world_or_algo_is_a_usage_error(capsys):
    for argv in (
        ["mountain"],
        ["gridworld", "--algo", "magic"],
        ["gridworld", "--method", "value"],
        ["gridworld", "--gamma", "x"],
    ):
        with pytest.raises(SystemExit) as exc:
            run_plan(capsys, *argv)
        assert exc.value.code == 2
