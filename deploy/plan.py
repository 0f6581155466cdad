"""`qfleet plan`: solve a small world exactly (no learning, no Ray).

    qfleet plan gridworld [--gamma G] [--noise N] [--living-reward R] [--method value|policy] [--json]

Prints the optimal values and policy of the course's 4x3 grid world as two
grids (top row 3 first; the wall '#'; exit cells show their reward), then the
number of iterations. With --json it prints exactly one JSON object instead:

    {"values": {"1,1": 0.4964, ...}, "policy": {"1,1": "N", ..., "4,3": "exit"}, "iterations": 35}

keyed "column,row" over every non-wall cell. An exit cell's value is its exit
reward and its policy is "exit" (its only action). "iterations" counts
Bellman backups for --method value (the default, to tolerance 1e-10) and
evaluate-improve rounds for --method policy.

Exit status: 0 solved; 2 for bad input (gamma outside (0, 1], noise outside
[0, 1], or a combination with no finite solution, e.g. gamma 1 with a
positive living reward).
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from common.mdp.gridworld import ACTION_NAMES, EXIT_NAME, GridWorld
from common.mdp.planning import MDPError, NotConvergedError, greedy_policy, policy_iteration, value_iteration

VALUE_TOL = 1e-10


def add_plan_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `plan` on the CLI's subparsers; its func is `plan_main`."""
    plan = subparsers.add_parser("plan", help="solve the grid world exactly (value or policy iteration)")
    plan.add_argument("world", choices=["gridworld"], help="the world to solve")
    plan.add_argument("--gamma", type=float, default=0.9, help="discount in (0, 1] (default 0.9)")
    plan.add_argument("--noise", type=float, default=0.2, help="probability of slipping sideways, in [0, 1] (default 0.2)")
    plan.add_argument("--living-reward", type=float, default=0.0, help="reward of every non-exit step (default 0)")
    plan.add_argument("--method", choices=["value", "policy"], default="value", help="value iteration (default) or policy iteration")
    plan.add_argument("--json", action="store_true", help="print one JSON object instead of grids")
    plan.set_defaults(func=plan_main)
    return plan


def _fail(message: str) -> int:
    print(f"qfleet plan: {message}", file=sys.stderr)
    return 2


def plan_main(args: argparse.Namespace) -> int:
    if not 0.0 < args.gamma <= 1.0:
        return _fail(f"--gamma must be in (0, 1], got {args.gamma}")
    if not 0.0 <= args.noise <= 1.0:
        return _fail(f"--noise must be in [0, 1], got {args.noise}")
    if not math.isfinite(args.living_reward):
        return _fail(f"--living-reward must be a finite number, got {args.living_reward}")

    world = GridWorld(noise=args.noise, living_reward=args.living_reward)
    mdp = world.to_mdp(args.gamma)
    try:
        if args.method == "value":
            solution = value_iteration(mdp, tol=VALUE_TOL)
            V, policy, iterations = solution.V, greedy_policy(solution.Q), solution.iterations
        else:
            V_policy = policy_iteration(mdp)
            V, policy, iterations = V_policy.V, V_policy.policy, V_policy.iterations
    except (NotConvergedError, MDPError) as e:
        return _fail(f"no finite solution for gamma={args.gamma}, living reward={args.living_reward}: {e}")

    if args.json:
        names = {
            f"{c},{r}": EXIT_NAME if world.is_exit(s) else ACTION_NAMES[int(policy[s])]
            for s, (c, r) in enumerate(world.cells)
        }
        print(json.dumps({"values": world.values_by_cell(V), "policy": names, "iterations": iterations}))
        return 0

    method = "value iteration" if args.method == "value" else "policy iteration"
    print(f"grid world: gamma={args.gamma:g} noise={args.noise:g} living reward={args.living_reward:g}")
    print("\nvalues:")
    print(world.format_values(V))
    print("\npolicy:")
    print(world.format_policy(policy))
    print(f"\n{method}: {iterations} iterations")
    return 0
