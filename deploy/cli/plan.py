"""`qfleet plan`: solve the course's 4x3 grid world exactly (value or policy
iteration) or evaluate a policy in it, no learning and no Ray
(docs/course.md says what it prints)."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from common.mdp.gridworld import ACTION_NAMES, EXIT_NAME, GridWorld
from common.mdp.planning import (
    MDPError,
    NotConvergedError,
    evaluate_policy,
    greedy_policy,
    policy_iteration,
    value_iteration,
)
from deploy.cli.spine import OK, declare, fail

VALUE_TOL = 1e-10
ALGOS = ("value-iteration", "policy-iteration", "policy-evaluation")
RANDOM = "random"

HELP = "solve the grid world exactly (value or policy iteration) or evaluate a policy"
DESCRIPTION = "Solve the course's 4x3 grid world exactly, or evaluate a policy in it."

EPILOG = """\
examples:
  qfleet plan gridworld                        # value iteration, gamma 0.9
  qfleet plan gridworld --algo policy-iteration --gamma 1 --living-reward -0.04
  # V of the uniformly random policy
  qfleet plan gridworld --algo policy-evaluation
  qfleet plan gridworld --algo policy-evaluation --policy EEE/NN/NWNW --json
"""


def add_plan_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `plan` on the CLI's subparsers; its func is `plan_main`."""
    plan = declare(subparsers, "plan", plan_main, HELP, DESCRIPTION, EPILOG)
    plan.add_argument("world", choices=["gridworld"], metavar="WORLD", help="the world to solve: gridworld")
    plan.add_argument(
        "--algo",
        choices=ALGOS,
        default="value-iteration",
        help="value-iteration (default), policy-iteration or policy-evaluation",
    )
    plan.add_argument(
        "--policy",
        default=None,
        help="policy-evaluation: 'random' (default), 'optimal', or N/E/S/W per non-exit cell, top row first (e.g. EEE/NN/NWNW)",
    )
    plan.add_argument("--gamma", type=float, default=0.9, help="discount in (0, 1] (default 0.9)")
    plan.add_argument(
        "--noise", type=float, default=0.2, help="probability of slipping sideways, in [0, 1] (default 0.2)"
    )
    plan.add_argument("--living-reward", type=float, default=0.0, help="reward of every non-exit step (default 0)")
    plan.add_argument("--json", action="store_true", help="print one JSON object instead of grids")
    return plan


def policy_cells(world: GridWorld) -> list[int]:
    """The states a policy string names, in its order: non-exit cells, top row first, left to right."""
    return [
        world.state_of(c, r)
        for r in range(world.height, 0, -1)
        for c in range(1, world.width + 1)
        if (c, r) in world.cells and not world.is_exit(world.state_of(c, r))
    ]


def parse_policy(world: GridWorld, text: str) -> np.ndarray:
    """A policy string (see the module docstring) as an (S,) action array; ValueError saying what is wrong."""
    letters = [ch for ch in text.upper() if ch not in "/ "]
    cells = policy_cells(world)
    if len(letters) != len(cells) or any(ch not in ACTION_NAMES for ch in letters):
        order = " ".join(f"{world.cell_of(s)[0]},{world.cell_of(s)[1]}" for s in cells)
        raise ValueError(
            f"--policy {text!r}: expected 'random', 'optimal' or {len(cells)} letters of N/E/S/W, "
            f"one per non-exit cell in this order: {order}"
        )
    policy = np.zeros(world.num_states, dtype=np.int64)
    for s, ch in zip(cells, letters):
        policy[s] = ACTION_NAMES.index(ch)
    return policy


def plan_main(args: argparse.Namespace) -> int:
    if not 0.0 < args.gamma <= 1.0:
        return fail(f"--gamma must be in (0, 1], got {args.gamma}", "plan")
    if not 0.0 <= args.noise <= 1.0:
        return fail(f"--noise must be in [0, 1], got {args.noise}", "plan")
    if not math.isfinite(args.living_reward):
        return fail(f"--living-reward must be a finite number, got {args.living_reward}", "plan")
    if args.policy is not None and args.algo != "policy-evaluation":
        return fail(f"--policy applies to --algo policy-evaluation, not {args.algo}", "plan")

    world = GridWorld(noise=args.noise, living_reward=args.living_reward)
    mdp = world.to_mdp(args.gamma)
    policy_name = args.policy or RANDOM
    iterations = None
    try:
        if args.algo == "value-iteration":
            values = value_iteration(mdp, tol=VALUE_TOL)
            V, policy, iterations = values.V, greedy_policy(values.Q), values.iterations
        elif args.algo == "policy-iteration":
            solved = policy_iteration(mdp)
            V, policy, iterations = solved.V, solved.policy, solved.iterations
        elif policy_name == RANDOM:
            policy = None
            V = evaluate_policy(mdp, np.full((mdp.num_states, mdp.num_actions), 1.0 / mdp.num_actions))
        else:
            policy = policy_iteration(mdp).policy if policy_name == "optimal" else parse_policy(world, policy_name)
            V = evaluate_policy(mdp, policy)
    except (NotConvergedError, MDPError) as e:
        return fail(f"no finite solution for gamma={args.gamma}, living reward={args.living_reward}: {e}", "plan")
    except ValueError as e:  # a malformed policy string
        return fail(str(e), "plan")

    if args.json:
        names = {
            f"{c},{r}": EXIT_NAME if world.is_exit(s) else (RANDOM if policy is None else ACTION_NAMES[int(policy[s])])
            for s, (c, r) in enumerate(world.cells)
        }
        out = {"algo": args.algo, "values": world.values_by_cell(V), "policy": names}
        if iterations is not None:
            out["iterations"] = iterations
        print(json.dumps(out))
        return OK

    print(f"grid world: gamma={args.gamma:g} noise={args.noise:g} living reward={args.living_reward:g}")
    print("\nvalues:")
    print(world.format_values(V))
    if policy is None:
        print("\npolicy: uniformly random (each action 1/4)")
    else:
        print("\npolicy:")
        print(world.format_policy(policy))
    if iterations is None:
        print("\npolicy evaluation: exact, one linear solve of (I - gamma P_pi) V = R_pi")
    else:
        print(f"\n{args.algo.replace('-', ' ')}: {iterations} iterations")
    return OK
