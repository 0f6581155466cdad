"""A reference tabular learner (TD(0), Q-learning, SARSA, linear Q) run on one problem and measured
against the exact answer: what `qfleet tabular` prints (deploy/cli/tabular.py parses and shows it)."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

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
from common.mdp.tabular import linear_q_learning, one_hot_features, polynomial_lr, q_learning, sarsa, td0
from common.mdp.toy_text import NoTransitionTableError, initial_states, transition_table_mdp, transition_table_of

ALGOS = ("td0", "q-learning", "sarsa", "linear-q")
ALGO_NAMES = {"td0": "TD(0)", "q-learning": "Q-learning", "sarsa": "SARSA", "linear-q": "linear Q-learning"}
# The n-th update of a pair uses alpha * HARMONIC_SCALE / (HARMONIC_SCALE + n).
HARMONIC_SCALE = 3.0
VALUE_TOL = 1e-10


@dataclass(frozen=True)
class Settings:
    """One run of a learner: its name (ALGOS) and knobs, each already checked."""

    algo: str
    episodes: int
    alpha: float
    alpha_schedule: str  # "harmonic" or "constant"
    gamma: float
    seed: int
    epsilon: float  # q-learning, sarsa, linear-q
    policy: str  # td0: "random" or "optimal"


@dataclass
class Problem:
    """What the learner runs on and what its table is compared with."""

    name: str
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


class ProblemError(ValueError):
    """A problem a tabular learner cannot run on or be measured on; the message says why, in one line."""


def one_line(text: object) -> str:
    return re.sub(r"\s+", " ", str(text)).strip()


def gridworld_problem(name: str, noise: float, living_reward: float, gamma: float) -> Problem:
    """The 4x3 grid world, each episode starting in a random cell (exploring starts)."""
    grid_env = GridWorldEnv(noise=noise, living_reward=living_reward, exploring_starts=True)
    world = grid_env.grid
    live = np.array([s for s in range(world.num_states) if s != world.terminal_state])
    return Problem(
        name=name,
        title=f"grid world: noise={noise:g} living reward={living_reward:g}, each episode starting in a random cell",
        env=grid_env,
        num_states=world.num_states,
        num_actions=world.num_actions,
        action_names=["N", "E", "S", "W"],
        labels=[f"{c},{r}" for c, r in world.cells],
        states=live,
        compared=live,
        mdp=world.to_mdp(gamma),
        no_model_reason="",
        world=world,
    )


def _space_text(space: gym.Space) -> str:
    shape = getattr(space, "shape", None)
    return f"{type(space).__name__}{tuple(shape) if shape else ''}"


def env_problem(name: str, env: gym.Env, gamma: float) -> Problem:
    """A Gymnasium env of Discrete observations and actions; its exact model from env.unwrapped.P where it has one."""
    obs_space, act_space = env.observation_space, env.action_space
    hint = " (for the grid world use 'gridworld')" if name.startswith("qfleet/") else ""
    if not isinstance(obs_space, gym.spaces.Discrete) or int(obs_space.start) != 0:
        raise ProblemError(
            f"{name}: observation space {_space_text(obs_space)} is not Discrete from 0; tabular learners need a finite set of states{hint}"
        )
    if not isinstance(act_space, gym.spaces.Discrete) or int(act_space.start) != 0:
        raise ProblemError(f"{name}: action space {_space_text(act_space)} is not Discrete from 0")
    S, A = int(obs_space.n), int(act_space.n)
    mdp, reason, compared = None, "", np.arange(S)
    try:
        P = transition_table_of(env)
        if len(P) != S:
            raise NoTransitionTableError(f"env.unwrapped.P has {len(P)} states, the observation space {S}")
        mdp = transition_table_mdp(P, gamma, num_actions=A)
        # Only the states a step can be taken from get updated: those reachable from a start
        # without ending the episode (the MDP's extra terminal state is not one of the env's).
        compared = np.flatnonzero(reachable_states(mdp, initial_states(env, S))[:S])
    except (NoTransitionTableError, MDPError) as e:
        reason = one_line(e)
    return Problem(
        name=name,
        title=f"{name}: {S} states, {A} actions" + ("; exact model from env.unwrapped.P" if mdp else ""),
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


def exact_answers(problem: Problem, run: Settings) -> dict[str, np.ndarray]:
    """The exact answers the learner is compared with, over all of the model's states ({} without a model)."""
    mdp = problem.mdp
    if mdp is None:
        if run.algo == "td0" and run.policy == "optimal":
            raise ProblemError(
                f"--policy optimal needs an exact model, and {problem.name} has none ({problem.no_model_reason})"
            )
        return {}
    try:
        q_star = value_iteration(mdp, tol=VALUE_TOL).Q
        exact = {"q_star": q_star}
        if run.algo == "sarsa":
            exact["q_eps"] = epsilon_greedy_policy_iteration(mdp, run.epsilon).Q
        if run.algo == "td0":
            exact["policy_probs"] = _policy_probs(mdp, run.policy, q_star)
            exact["v_pi"] = evaluate_policy(mdp, exact["policy_probs"])
    except (NotConvergedError, MDPError) as e:
        raise ProblemError(f"no finite exact answer at gamma={run.gamma:g}: {one_line(e)}") from None
    return exact


def _policy_probs(mdp: MDP, name: str, q_star: np.ndarray) -> np.ndarray:
    S, A = mdp.num_states, mdp.num_actions
    if name == "random":
        return np.full((S, A), 1.0 / A)
    return np.eye(A)[greedy_policy(q_star)]


def learn(env: gym.Env, problem: Problem, run: Settings, exact: dict[str, np.ndarray]) -> np.ndarray:
    """Run the learner on env (problem.env, perhaps wrapped); returns its table: V (S,) for td0, else Q (S, A)."""
    rng = np.random.default_rng(run.seed)
    S, A = problem.num_states, problem.num_actions
    harmonic = run.alpha_schedule == "harmonic"
    lr = polynomial_lr(run.alpha, 1.0, scale=HARMONIC_SCALE) if harmonic else run.alpha
    common: dict[str, Any] = {"num_episodes": run.episodes, "gamma": run.gamma, "rng": rng}
    if run.algo == "td0":
        policy_probs = exact.get("policy_probs", np.full((S, A), 1.0 / A))
        return td0(env, policy_probs[:S], lr=lr, **common)
    if run.algo == "q-learning":
        return q_learning(env, lr=lr, epsilon=run.epsilon, **common)
    if run.algo == "sarsa":
        return sarsa(env, lr=lr, epsilon=run.epsilon, **common)
    # Features one-hot over (s, a): tabular Q-learning whose step size follows
    # the run's step count; steps / features is about each pair's update count.
    n = S * A
    step_lr = (lambda t: run.alpha * HARMONIC_SCALE / (HARMONIC_SCALE + t / n)) if harmonic else run.alpha
    return linear_q_learning(env, one_hot_features(S, A), n, lr=step_lr, epsilon=run.epsilon, **common).reshape(S, A)


def _distance(learned: np.ndarray, exact: np.ndarray, states: np.ndarray) -> float:
    return float(np.max(np.abs(learned[states] - exact[states])))


def measure(problem: Problem, run: Settings, table: np.ndarray, exact: dict[str, np.ndarray], ran: dict) -> dict:
    """The learned table and how far it is from the exact answer, as `qfleet tabular --json` prints it;
    `ran` says how long the run was (episodes, steps, wall_s)."""
    states = problem.states
    result: dict[str, Any] = {"env": problem.name, "algo": run.algo, "gamma": run.gamma, **ran}
    result.update(alpha=run.alpha, alpha_schedule=run.alpha_schedule, seed=run.seed)
    if problem.world is not None:
        result["noise"], result["living_reward"] = problem.world.noise, problem.world.living_reward
    if run.algo == "td0":
        result["policy"] = run.policy
        result["V"] = {problem.labels[i]: float(table[s]) for i, s in enumerate(states)}
    else:
        result["epsilon"] = run.epsilon
        result["actions"] = problem.action_names
        result["Q"] = {problem.labels[i]: [float(q) for q in table[s]] for i, s in enumerate(states)}
    result["exact_model"] = problem.mdp is not None
    if problem.mdp is None:
        result["no_exact_model"] = problem.no_model_reason
    else:
        result.update(_distances(problem, run, table, exact))
    return result


def _distances(problem: Problem, run: Settings, table: np.ndarray, exact: dict[str, np.ndarray]) -> dict:
    states, compared = problem.states, problem.compared
    label_of = dict(zip(states.tolist(), problem.labels))
    out: dict[str, Any] = {"states_left_out": [label_of[s] for s in states.tolist() if s not in set(compared.tolist())]}
    if run.algo == "td0":
        out["distance_to_v_pi"] = _distance(table, exact["v_pi"], compared)
        out["fixed_point"] = "v_pi"
        return out
    out["distance_to_q_star"] = _distance(table, exact["q_star"], compared)
    out["fixed_point"] = "q_star"
    if run.algo == "sarsa":
        out["distance_to_q_eps_greedy"] = _distance(table, exact["q_eps"], compared)
        out["fixed_point"] = "q_eps_greedy"
    # States where the table's greedy action is not optimal (Q* short of V* by more than rounding).
    greedy, best = greedy_policy(table[compared]), exact["q_star"][compared]
    chosen = best[np.arange(len(compared)), greedy]
    out["greedy_suboptimal_states"] = int((chosen < best.max(axis=1) - 1e-9).sum())
    return out
