"""`qfleet tabular`: run a reference tabular learner (TD(0), Q-learning, SARSA,
linear Q) and measure it against the exact answer, no Ray
(docs/course.md says how each is run and measured)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap
import time

import gymnasium as gym
import numpy as np

from common.mdp.measured import (
    ALGO_NAMES,
    ALGOS,
    HARMONIC_SCALE,
    Problem,
    ProblemError,
    Settings,
    env_problem,
    exact_answers,
    gridworld_problem,
    learn,
    measure,
    one_line,
)
from common.mdp.planning import greedy_policy
from deploy.cli.spine import OK, declare, fail
from deploy.tools import liveline
from deploy.tools.liveline import LiveLine

GRIDWORLD = "gridworld"
DEFAULT_EPISODES = 50_000
# td0's default policy walks at random: its episodes are about 4x longer (10,000 take about 2 s).
DEFAULT_TD0_EPISODES = 10_000
DEFAULT_EPSILON = 0.5
DEFAULT_NOISE = 0.2
DEFAULT_LIVING_REWARD = 0.0  # what `qfleet plan` and deploy/configs/gridworld*.toml use: one world for all three
# With every default, the grid world's q-learning ends within this of Q* and
# sarsa within this of its epsilon-greedy fixed point. Over seeds 0-29 the
# worst were 0.043 (q-learning) and 0.039 (sarsa), the medians 0.021 and
# 0.020, each run about 3 s (measured with living reward 0, the default
# since it became plan's; with -0.04 they had been 0.033 and 0.027).
DEFAULT_BOUND = 0.05

ENV_HELP = "'gridworld' (the 4x3 grid world) or a Gymnasium id with Discrete observations, e.g. FrozenLake-v1"
HELP = "run a reference tabular learner (TD(0), Q-learning, SARSA, linear Q) against the exact answer"
DESCRIPTION = textwrap.fill(
    "Run a reference tabular learner and print its table and its distance to the exact answer.", 78
)

EPILOG = f"""\
examples:
  # max |Q - Q*| < {DEFAULT_BOUND} with these defaults
  qfleet tabular gridworld --algo q-learning
  # SARSA's fixed point is not Q*: both distances
  qfleet tabular gridworld --algo sarsa --epsilon 0.2
  # AIMA's world
  qfleet tabular gridworld --algo td0 --policy optimal --gamma 1 \\
      --living-reward -0.04
  qfleet tabular FrozenLake-v1 --algo q-learning --episodes 50000 --json

With the defaults, gridworld's q-learning ends within {DEFAULT_BOUND} of Q* and
sarsa within {DEFAULT_BOUND} of its fixed point (the worst over seeds 0-29:
0.043 and 0.039), in about 3 s.
"""


class UsageError(ValueError):
    """Bad input: reported as one line, exit status 2."""


def add_tabular_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `tabular` on the CLI's subparsers; its func is `tabular_main`."""
    p = declare(subparsers, "tabular", tabular_main, HELP, DESCRIPTION, EPILOG)
    p.add_argument("env", metavar="ENV", help=ENV_HELP)
    p.add_argument("--algo", choices=ALGOS, required=True, help="the learner")
    p.add_argument(
        "--episodes",
        type=int,
        default=None,
        help=f"episodes to learn from (default {DEFAULT_EPISODES:,}; td0 {DEFAULT_TD0_EPISODES:,})",
    )
    p.add_argument("--alpha", type=float, default=1.0, help="step size in (0, 1] of a pair's first update (default 1)")
    p.add_argument(
        "--alpha-schedule",
        choices=("harmonic", "constant"),
        default="harmonic",
        help=f"harmonic: the n-th update of a pair uses alpha*{HARMONIC_SCALE:g}/({HARMONIC_SCALE:g}+n) (default); constant: alpha",
    )
    _optional_float(p, "--epsilon", f"exploration in [0, 1] of q-learning, sarsa, linear-q (default {DEFAULT_EPSILON})")
    p.add_argument(
        "--policy", choices=("random", "optimal"), default=None, help="td0: the policy evaluated (default random)"
    )
    p.add_argument("--gamma", type=float, default=0.9, help="discount in (0, 1] (default 0.9)")
    p.add_argument("--seed", type=int, default=0, help="seed of the whole run (default 0)")
    _optional_float(p, "--noise", f"gridworld: probability of slipping sideways (default {DEFAULT_NOISE})")
    _optional_float(p, "--living-reward", f"gridworld: reward of every non-exit step (default {DEFAULT_LIVING_REWARD})")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    return p


def _optional_float(p: argparse.ArgumentParser, flag: str, text: str) -> None:
    """A float option left None when not given: its default depends on the env or the algorithm."""
    p.add_argument(flag, type=float, default=None, help=text)


def make_problem(args: argparse.Namespace) -> Problem:
    """The grid world, or the Gymnasium env args.env names (UsageError: one line)."""
    if args.env == GRIDWORLD:
        noise = DEFAULT_NOISE if args.noise is None else args.noise
        living = DEFAULT_LIVING_REWARD if args.living_reward is None else args.living_reward
        if not 0.0 <= noise <= 1.0:
            raise UsageError(f"--noise must be in [0, 1], got {noise}")
        if not math.isfinite(living):
            raise UsageError(f"--living-reward must be a finite number, got {living}")
        return gridworld_problem(GRIDWORLD, noise, living, args.gamma)
    for flag, value in (("--noise", args.noise), ("--living-reward", args.living_reward)):
        if value is not None:
            raise UsageError(f"{flag} applies to gridworld only, not {args.env}")
    import common.envs  # noqa: F401  (registers the qfleet ids, so they get the message below)

    try:
        env = gym.make(args.env)
    except gym.error.Error as e:
        raise UsageError(f"unknown env {args.env!r} (use 'gridworld' or a Gymnasium id): {one_line(e)}") from None
    except Exception as e:  # noqa: BLE001  (an env's own constructor may raise anything: still bad input, one line)
        raise UsageError(f"cannot make env {args.env!r}: {one_line(e)}") from None
    return env_problem(args.env, env, args.gamma)


# ---------------------------------------------------------------- progress


class Progress(gym.Wrapper):
    """Counts steps and finished episodes; on a terminal, one live line once a run takes over a second."""

    def __init__(self, env: gym.Env, algo: str, episodes: int, stream=None, clock=time.monotonic):
        super().__init__(env)
        self.algo, self.total = algo, episodes
        self.steps = self.episodes = 0
        self._line = LiveLine(stream if stream is not None else sys.stderr, clock, liveline.AFTER_S, liveline.PERIOD_S)
        self.clock, self.start = clock, self._line.start

    def step(self, action):
        out = super().step(action)
        self.steps += 1
        if out[2] or out[3]:
            self.episodes += 1
            now = self._line.due()
            if now is not None:
                self._line.show(self.line(now), now)
        return out

    def line(self, now: float) -> str:
        return (
            f"[{now - self.start:6.1f}s] {self.algo}  episodes {self.episodes:>9,} / {self.total:,}  "
            f"steps {self.steps:>11,}"
        )

    def done(self) -> float:
        """Clear the live line; returns the seconds the run took."""
        self._line.close()
        return self.clock() - self.start


# ---------------------------------------------------------------- the run the arguments ask for


def _settings(args: argparse.Namespace) -> Settings:
    """The run the arguments ask for, each checked and each default filled in (UsageError: one line)."""
    if args.episodes is None:
        args.episodes = DEFAULT_TD0_EPISODES if args.algo == "td0" else DEFAULT_EPISODES
    if args.episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {args.episodes}")
    if not 0.0 < args.alpha <= 1.0:
        raise UsageError(f"--alpha must be in (0, 1], got {args.alpha}")
    if not 0.0 < args.gamma <= 1.0:
        raise UsageError(f"--gamma must be in (0, 1], got {args.gamma}")
    if args.algo == "td0":
        if args.epsilon is not None:
            raise UsageError("--epsilon applies to q-learning, sarsa and linear-q; td0 follows --policy")
    else:
        if args.policy is not None:
            raise UsageError(f"--policy applies to td0; {args.algo} learns its own policy")
        if args.epsilon is not None and not 0.0 <= args.epsilon <= 1.0:
            raise UsageError(f"--epsilon must be in [0, 1], got {args.epsilon}")
    given = {name: getattr(args, name) for name in ("algo", "episodes", "alpha", "alpha_schedule", "gamma", "seed")}
    epsilon = DEFAULT_EPSILON if args.epsilon is None else args.epsilon
    return Settings(**given, epsilon=epsilon, policy=args.policy or "random")


# ---------------------------------------------------------------- the command


def tabular_main(args: argparse.Namespace) -> int:
    try:
        run = _settings(args)
        problem = make_problem(args)
        exact = exact_answers(problem, run)
    except (UsageError, ProblemError) as e:
        return fail(str(e), "tabular")
    env = Progress(problem.env, run.algo, run.episodes)
    table = learn(env, problem, run, exact)
    seconds = env.done()
    result = measure(
        problem, run, table, exact, {"episodes": env.episodes, "steps": env.steps, "wall_s": round(seconds, 3)}
    )
    if args.json:
        print(json.dumps(result))
    else:
        print(_text(problem, run, table, result))
    return OK


def _text(problem: Problem, run: Settings, table: np.ndarray, result: dict) -> str:
    lines = [f"{problem.title}; gamma={run.gamma:g}"]
    schedule = (
        f"alpha {run.alpha:g}*{HARMONIC_SCALE:g}/({HARMONIC_SCALE:g}+n)"
        if run.alpha_schedule == "harmonic"
        else f"alpha {run.alpha:g} constant"
    )
    how = f"policy {result['policy']}" if run.algo == "td0" else f"epsilon {run.epsilon:g}"
    if run.algo == "linear-q":
        how = f"one-hot features, {how}"
    lines.append(
        f"{ALGO_NAMES[run.algo]}: {result['episodes']:,} episodes, {result['steps']:,} steps in {result['wall_s']:.1f}s "
        f"({schedule}, {how}, seed {run.seed})"
    )
    lines += [""] + _tables(problem, run, table) + [""]
    if problem.mdp is None:
        lines.append(f"no exact model: {problem.no_model_reason}; nothing to measure the table against")
        return "\n".join(lines)
    n_states = len(problem.compared)
    left_out = len(result["states_left_out"])
    where = f"{n_states} states"
    skipped = f"; {left_out} states no step is taken from are left out" if left_out else ""
    if run.algo == "td0":
        lines.append(
            f"max |V - V^pi| = {result['distance_to_v_pi']:.4f} over {where}{skipped} "
            f"(V^pi: the exact value of the {result['policy']} policy, which TD(0) converges to)"
        )
        return "\n".join(lines)
    over = f"over {where} x {problem.num_actions} actions{skipped}"
    if run.algo == "sarsa":
        lines.append(
            f"max |Q - Q*|    = {result['distance_to_q_star']:.4f} {over} (Q*: the optimal Q, not what SARSA converges to)"
        )
        lines.append(
            f"max |Q - Q^eps| = {result['distance_to_q_eps_greedy']:.4f} (Q^eps: the Q of the best {run.epsilon:g}-greedy policy, "
            "SARSA's fixed point with a fixed epsilon)"
        )
    else:
        lines.append(
            f"max |Q - Q*| = {result['distance_to_q_star']:.4f} {over} (Q*: the optimal Q, which {ALGO_NAMES[run.algo]} converges to)"
        )
    bad = result["greedy_suboptimal_states"]
    verdict = "optimal in every state" if bad == 0 else f"not optimal in {bad} of {n_states} states"
    lines.append(f"greedy policy of the table: {verdict}")
    return "\n".join(lines)


def _tables(problem: Problem, run: Settings, table: np.ndarray) -> list[str]:
    world = problem.world
    if world is not None:
        if run.algo == "td0":
            return ["V:", world.format_values(table, decimals=3)]
        out = []
        for a, name in enumerate(problem.action_names):
            out += [f"Q(s, {name}):", world.format_values(table[:, a], decimals=3), ""]
        out += [
            "max_a Q:",
            world.format_values(table.max(axis=1), decimals=3),
            "",
            "greedy policy:",
            world.format_policy(greedy_policy(table)),
        ]
        return out
    if run.algo == "td0":
        header, rows = ["state", "V"], [[problem.labels[i], f"{table[s]:+.4f}"] for i, s in enumerate(problem.states)]
    else:
        header = ["state", *[f"Q(s,{a})" for a in problem.action_names], "max_a Q", "greedy"]
        rows = [
            [
                problem.labels[i],
                *[f"{q:+.4f}" for q in table[s]],
                f"{table[s].max():+.4f}",
                problem.action_names[int(table[s].argmax())],
            ]
            for i, s in enumerate(problem.states)
        ]
    widths = [max(len(r[j]) for r in [header, *rows]) for j in range(len(header))]
    return ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in [header, *rows]]
