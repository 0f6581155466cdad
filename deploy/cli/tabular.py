"""`qfleet tabular`: run a reference tabular learner (TD(0), Q-learning, SARSA,
linear Q) and measure it against the exact answer, no Ray
(docs/course.md says how each is run and measured)."""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import textwrap
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from common.mdp.gridworld import GridWorld, GridWorldEnv
from common.mdp.planning import (
    MDP,
    MDPError,
    NotConvergedError,
    epsilon_greedy_policy_iteration,
    evaluate_policy,
    greedy_policy,
    reachable_states,
    value_iteration,
)
from common.mdp.tabular import (
    linear_q_learning,
    one_hot_features,
    polynomial_lr,
    q_learning,
    sarsa,
    td0,
)
from common.mdp.toy_text import (
    NoTransitionTableError,
    initial_states,
    transition_table_mdp,
    transition_table_of,
)
from deploy.cli.spine import OK, declare, fail
from deploy.tools import liveline
from deploy.tools.liveline import LiveLine

ALGOS = ("td0", "q-learning", "sarsa", "linear-q")
GRIDWORLD = "gridworld"
DEFAULT_EPISODES = 50_000
# td0's default policy walks at random: its episodes are about 4x longer (10,000 take about 2 s).
DEFAULT_TD0_EPISODES = 10_000
DEFAULT_EPSILON = 0.5
DEFAULT_NOISE = 0.2
DEFAULT_LIVING_REWARD = 0.0  # what `qfleet plan` and deploy/configs/gridworld*.toml use: one world for all three
# The n-th update of a pair uses alpha * HARMONIC_SCALE / (HARMONIC_SCALE + n).
HARMONIC_SCALE = 3.0
# With every default, the grid world's q-learning ends within this of Q* and
# sarsa within this of its epsilon-greedy fixed point. Over seeds 0-29 the
# worst were 0.043 (q-learning) and 0.039 (sarsa), the medians 0.021 and
# 0.020, each run about 3 s (measured with living reward 0, the default
# since it became plan's; with -0.04 they had been 0.033 and 0.027).
DEFAULT_BOUND = 0.05
VALUE_TOL = 1e-10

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
    p.add_argument(
        "env",
        metavar="ENV",
        help="'gridworld' (the 4x3 grid world) or a Gymnasium id with Discrete observations, e.g. FrozenLake-v1",
    )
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


# ---------------------------------------------------------------- the problem: env, exact model, display


@dataclass
class Problem:
    """What the learner runs on and what its table is compared with."""

    title: str
    env: gym.Env
    num_states: int
    num_actions: int
    action_names: list[str]
    labels: list[str]
    """One label per compared state: "col,row" in the grid world, else the state's index."""
    states: np.ndarray
    """The learner's states that are printed (the grid world's terminal state is left out)."""
    compared: np.ndarray
    """Those of `states` the distance is measured over: the ones a step can be taken from (all of the grid world's)."""
    mdp: MDP | None
    """The exact model: its states 0..num_states-1 are the env's (a toy-text MDP has one more, terminal)."""
    no_model_reason: str
    world: GridWorld | None = None


def _one_line(text: object) -> str:
    return re.sub(r"\s+", " ", str(text)).strip()


def _space_text(space: gym.Space) -> str:
    shape = getattr(space, "shape", None)
    return f"{type(space).__name__}{tuple(shape) if shape else ''}"


def make_problem(args: argparse.Namespace) -> Problem:
    if args.env == GRIDWORLD:
        noise = DEFAULT_NOISE if args.noise is None else args.noise
        living = DEFAULT_LIVING_REWARD if args.living_reward is None else args.living_reward
        if not 0.0 <= noise <= 1.0:
            raise UsageError(f"--noise must be in [0, 1], got {noise}")
        if not math.isfinite(living):
            raise UsageError(f"--living-reward must be a finite number, got {living}")
        grid_env = GridWorldEnv(noise=noise, living_reward=living, exploring_starts=True)
        world = grid_env.grid
        live = np.array([s for s in range(world.num_states) if s != world.terminal_state])
        return Problem(
            title=f"grid world: noise={noise:g} living reward={living:g}, each episode starting in a random cell",
            env=grid_env,
            num_states=world.num_states,
            num_actions=world.num_actions,
            action_names=["N", "E", "S", "W"],
            labels=[f"{c},{r}" for c, r in world.cells],
            states=live,
            compared=live,
            mdp=world.to_mdp(args.gamma),
            no_model_reason="",
            world=world,
        )
    for flag, value in (("--noise", args.noise), ("--living-reward", args.living_reward)):
        if value is not None:
            raise UsageError(f"{flag} applies to gridworld only, not {args.env}")
    import common.envs  # noqa: F401  (registers the qfleet ids, so they get the message below)

    try:
        env = gym.make(args.env)
    except gym.error.Error as e:
        raise UsageError(f"unknown env {args.env!r} (use 'gridworld' or a Gymnasium id): {_one_line(e)}") from None
    except Exception as e:  # noqa: BLE001  (an env's own constructor may raise anything: still bad input, one line)
        raise UsageError(f"cannot make env {args.env!r}: {_one_line(e)}") from None
    obs_space, act_space = env.observation_space, env.action_space
    hint = " (for the grid world use 'gridworld')" if args.env.startswith("qfleet/") else ""
    if not isinstance(obs_space, gym.spaces.Discrete) or int(obs_space.start) != 0:
        raise UsageError(
            f"{args.env}: observation space {_space_text(obs_space)} is not Discrete from 0; tabular learners need a finite set of states{hint}"
        )
    if not isinstance(act_space, gym.spaces.Discrete) or int(act_space.start) != 0:
        raise UsageError(f"{args.env}: action space {_space_text(act_space)} is not Discrete from 0")
    S, A = int(obs_space.n), int(act_space.n)
    mdp, reason, compared = None, "", np.arange(S)
    try:
        P = transition_table_of(env)
        if len(P) != S:
            raise NoTransitionTableError(f"env.unwrapped.P has {len(P)} states, the observation space {S}")
        mdp = transition_table_mdp(P, args.gamma, num_actions=A)
        # Only the states a step can be taken from get updated: those reachable from a start
        # without ending the episode (the MDP's extra terminal state is not one of the env's).
        compared = np.flatnonzero(reachable_states(mdp, initial_states(env, S))[:S])
    except (NoTransitionTableError, MDPError) as e:
        reason = _one_line(e)
    return Problem(
        title=f"{args.env}: {S} states, {A} actions" + ("; exact model from env.unwrapped.P" if mdp else ""),
        env=env,
        num_states=S,
        num_actions=A,
        action_names=[str(a) for a in range(A)],
        labels=[str(s) for s in range(S)],
        states=np.arange(S),
        compared=compared,
        mdp=mdp,
        no_model_reason=reason,
    )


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


# ---------------------------------------------------------------- learning


def _check(args: argparse.Namespace) -> None:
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


def _exact(problem: Problem, args: argparse.Namespace, epsilon: float) -> dict:
    """The exact answers the learner is compared with, over all of the model's states."""
    mdp = problem.mdp
    assert mdp is not None, "tabular_main asks for exact answers only with a model"
    try:
        q_star = value_iteration(mdp, tol=VALUE_TOL).Q
        exact = {"q_star": q_star}
        if args.algo == "sarsa":
            exact["q_eps"] = epsilon_greedy_policy_iteration(mdp, epsilon).Q
        if args.algo == "td0":
            exact["policy_probs"] = _policy_probs(mdp, args.policy or "random", q_star)
            exact["v_pi"] = evaluate_policy(mdp, exact["policy_probs"])
    except (NotConvergedError, MDPError) as e:
        raise UsageError(f"no finite exact answer at gamma={args.gamma:g}: {_one_line(e)}") from None
    return exact


def _policy_probs(mdp: MDP, name: str, q_star: np.ndarray) -> np.ndarray:
    S, A = mdp.num_states, mdp.num_actions
    if name == "random":
        return np.full((S, A), 1.0 / A)
    return np.eye(A)[greedy_policy(q_star)]


def learn(
    problem: Problem, args: argparse.Namespace, epsilon: float, policy_probs: np.ndarray
) -> tuple[np.ndarray, Progress, float]:
    """Run the learner; returns (its table: V (S,) for td0, else Q (S, A)), the counters, seconds taken."""
    env = Progress(problem.env, args.algo, args.episodes)
    rng = np.random.default_rng(args.seed)
    S, A = problem.num_states, problem.num_actions
    harmonic = args.alpha_schedule == "harmonic"
    lr = polynomial_lr(args.alpha, 1.0, scale=HARMONIC_SCALE) if harmonic else args.alpha
    common = {"num_episodes": args.episodes, "gamma": args.gamma, "rng": rng}
    if args.algo == "td0":
        table = td0(env, policy_probs[:S], lr=lr, **common)
    elif args.algo == "q-learning":
        table = q_learning(env, lr=lr, epsilon=epsilon, **common)
    elif args.algo == "sarsa":
        table = sarsa(env, lr=lr, epsilon=epsilon, **common)
    else:
        # Features one-hot over (s, a): tabular Q-learning whose step size follows
        # the run's step count; steps / features is about each pair's update count.
        n = S * A
        step_lr = (lambda t: args.alpha * HARMONIC_SCALE / (HARMONIC_SCALE + t / n)) if harmonic else args.alpha
        table = linear_q_learning(env, one_hot_features(S, A), n, lr=step_lr, epsilon=epsilon, **common).reshape(S, A)
    seconds = env.done()
    return table, env, seconds


# ---------------------------------------------------------------- the command


def tabular_main(args: argparse.Namespace) -> int:
    try:
        _check(args)
        problem = make_problem(args)
        epsilon = DEFAULT_EPSILON if args.epsilon is None else args.epsilon
        if problem.mdp is None and args.policy == "optimal":
            raise UsageError(
                f"--policy optimal needs an exact model, and {args.env} has none ({problem.no_model_reason})"
            )
        exact = _exact(problem, args, epsilon) if problem.mdp is not None else {}
    except UsageError as e:
        return fail(str(e), "tabular")
    S, A = problem.num_states, problem.num_actions
    uniform = np.full((S, A), 1.0 / A)
    table, counts, seconds = learn(problem, args, epsilon, exact.get("policy_probs", uniform))
    result = _result(problem, args, epsilon, table, counts, seconds, exact)
    if args.json:
        print(json.dumps(result))
    else:
        print(_text(problem, args, epsilon, table, result))
    return OK


def _distance(learned: np.ndarray, exact: np.ndarray, states: np.ndarray) -> float:
    return float(np.max(np.abs(learned[states] - exact[states])))


def _result(problem, args, epsilon, table, counts, seconds, exact) -> dict:
    states, compared = problem.states, problem.compared
    result = {
        "env": args.env,
        "algo": args.algo,
        "gamma": args.gamma,
        "episodes": counts.episodes,
        "steps": counts.steps,
        "wall_s": round(seconds, 3),
        "alpha": args.alpha,
        "alpha_schedule": args.alpha_schedule,
        "seed": args.seed,
    }
    if problem.world is not None:
        result["noise"], result["living_reward"] = problem.world.noise, problem.world.living_reward
    if args.algo == "td0":
        result["policy"] = args.policy or "random"
        result["V"] = {problem.labels[i]: float(table[s]) for i, s in enumerate(states)}
    else:
        result["epsilon"] = epsilon
        result["actions"] = problem.action_names
        result["Q"] = {problem.labels[i]: [float(q) for q in table[s]] for i, s in enumerate(states)}
    result["exact_model"] = problem.mdp is not None
    if problem.mdp is None:
        result["no_exact_model"] = problem.no_model_reason
        return result
    label_of = dict(zip(states.tolist(), problem.labels))
    result["states_left_out"] = [label_of[s] for s in states.tolist() if s not in set(compared.tolist())]
    if args.algo == "td0":
        result["distance_to_v_pi"] = _distance(table, exact["v_pi"], compared)
        result["fixed_point"] = "v_pi"
    else:
        result["distance_to_q_star"] = _distance(table, exact["q_star"], compared)
        result["fixed_point"] = "q_star"
        if args.algo == "sarsa":
            result["distance_to_q_eps_greedy"] = _distance(table, exact["q_eps"], compared)
            result["fixed_point"] = "q_eps_greedy"
        # States where the table's greedy action is not optimal (Q* short of V* by more than rounding).
        greedy, best = greedy_policy(table[compared]), exact["q_star"][compared]
        chosen = best[np.arange(len(compared)), greedy]
        result["greedy_suboptimal_states"] = int((chosen < best.max(axis=1) - 1e-9).sum())
    return result


ALGO_NAMES = {"td0": "TD(0)", "q-learning": "Q-learning", "sarsa": "SARSA", "linear-q": "linear Q-learning"}


def _text(problem: Problem, args, epsilon: float, table: np.ndarray, result: dict) -> str:
    lines = [f"{problem.title}; gamma={args.gamma:g}"]
    schedule = (
        f"alpha {args.alpha:g}*{HARMONIC_SCALE:g}/({HARMONIC_SCALE:g}+n)"
        if args.alpha_schedule == "harmonic"
        else f"alpha {args.alpha:g} constant"
    )
    how = f"policy {result['policy']}" if args.algo == "td0" else f"epsilon {epsilon:g}"
    if args.algo == "linear-q":
        how = f"one-hot features, {how}"
    lines.append(
        f"{ALGO_NAMES[args.algo]}: {result['episodes']:,} episodes, {result['steps']:,} steps in {result['wall_s']:.1f}s "
        f"({schedule}, {how}, seed {args.seed})"
    )
    lines += [""] + _tables(problem, args, table) + [""]
    if problem.mdp is None:
        lines.append(f"no exact model: {problem.no_model_reason}; nothing to measure the table against")
        return "\n".join(lines)
    n_states = len(problem.compared)
    left_out = len(result["states_left_out"])
    where = f"{n_states} states"
    skipped = f"; {left_out} states no step is taken from are left out" if left_out else ""
    if args.algo == "td0":
        lines.append(
            f"max |V - V^pi| = {result['distance_to_v_pi']:.4f} over {where}{skipped} "
            f"(V^pi: the exact value of the {result['policy']} policy, which TD(0) converges to)"
        )
        return "\n".join(lines)
    over = f"over {where} x {problem.num_actions} actions{skipped}"
    if args.algo == "sarsa":
        lines.append(
            f"max |Q - Q*|    = {result['distance_to_q_star']:.4f} {over} (Q*: the optimal Q, not what SARSA converges to)"
        )
        lines.append(
            f"max |Q - Q^eps| = {result['distance_to_q_eps_greedy']:.4f} (Q^eps: the Q of the best {epsilon:g}-greedy policy, "
            "SARSA's fixed point with a fixed epsilon)"
        )
    else:
        lines.append(
            f"max |Q - Q*| = {result['distance_to_q_star']:.4f} {over} (Q*: the optimal Q, which {ALGO_NAMES[args.algo]} converges to)"
        )
    bad = result["greedy_suboptimal_states"]
    verdict = "optimal in every state" if bad == 0 else f"not optimal in {bad} of {n_states} states"
    lines.append(f"greedy policy of the table: {verdict}")
    return "\n".join(lines)


def _tables(problem: Problem, args, table: np.ndarray) -> list[str]:
    world = problem.world
    if world is not None:
        if args.algo == "td0":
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
    if args.algo == "td0":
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
