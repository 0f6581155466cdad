"""Finite MDPs and their exact solutions: the ground truth the learners are checked against. More: docs/modules.md."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

# A row of T may miss 1 by this much (float sums over many successor states).
PROB_ATOL = 1e-8
# Policy iteration switches an action only when the new one is better by more than this.
IMPROVE_TOL = 1e-10


class MDPError(ValueError):
    """An MDP whose arrays have the wrong shapes or values."""


class ImproperPolicyError(MDPError):
    """Policy evaluation with gamma = 1 for a policy that never terminates from some states."""


class NotConvergedError(RuntimeError):
    """An iterative method that ran out of iterations before meeting its tolerance."""


@dataclass(frozen=True, eq=False)
class MDP:
    """A finite MDP with S states and A actions (arrays are copied to float64 / bool)."""

    T: np.ndarray
    """(S, A, S) transition probabilities T[s, a, s']; each T[s, a] sums to 1."""
    R: np.ndarray
    """(S, A) expected immediate reward of taking a in s."""
    terminal: np.ndarray
    """(S,) bool; terminal states absorb with zero reward and have value 0."""
    gamma: float
    """Discount in (0, 1]; gamma = 1 needs every evaluated policy to terminate."""

    def __post_init__(self) -> None:
        T = np.array(self.T, dtype=np.float64)
        R = np.array(self.R, dtype=np.float64)
        terminal = np.array(self.terminal, dtype=bool)
        if T.ndim != 3 or T.shape[0] != T.shape[2] or T.shape[0] == 0 or T.shape[1] == 0:
            raise MDPError(f"T must have shape (S, A, S) with S, A >= 1, got {T.shape}")
        S, A, _ = T.shape
        if R.shape != (S, A):
            raise MDPError(f"R must have shape (S, A) = {(S, A)}, got {R.shape}")
        if terminal.shape != (S,):
            raise MDPError(f"terminal must have shape (S,) = {(S,)}, got {terminal.shape}")
        if not (np.isfinite(T).all() and np.isfinite(R).all()):
            raise MDPError("T and R must be finite")
        if (T < 0).any():
            raise MDPError("T has negative probabilities")
        sums = T.sum(axis=2)
        bad = np.argwhere(np.abs(sums - 1.0) > PROB_ATOL)
        if len(bad):
            s, a = bad[0]
            raise MDPError(f"T[{s}, {a}] sums to {sums[s, a]!r}, not 1 ({len(bad)} rows off)")
        for t in np.flatnonzero(terminal):
            if not (np.abs(T[t, :, t] - 1.0) <= PROB_ATOL).all() or (R[t] != 0).any():
                raise MDPError(f"terminal state {t} must absorb (T[{t}, :, {t}] = 1) with zero reward")
        gamma = float(self.gamma)
        if not 0.0 < gamma <= 1.0:
            raise MDPError(f"gamma must be in (0, 1], got {self.gamma!r}")
        object.__setattr__(self, "T", T)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "terminal", terminal)
        object.__setattr__(self, "gamma", gamma)

    @property
    def num_states(self) -> int:
        return self.T.shape[0]

    @property
    def num_actions(self) -> int:
        return self.T.shape[1]

    def with_gamma(self, gamma: float) -> MDP:
        return MDP(self.T, self.R, self.terminal, gamma)


class ValueIterationResult(NamedTuple):
    V: np.ndarray
    """(S,) the last iterate; within gamma / (1 - gamma) * tol of V* when gamma < 1."""
    Q: np.ndarray
    """(S, A) one backup of V: R + gamma * T V."""
    iterations: int
    """Number of Bellman backups performed."""


class PolicyIterationResult(NamedTuple):
    policy: np.ndarray
    """(S,) int, optimal; terminal states get action 0."""
    V: np.ndarray
    """(S,) exact value of `policy`."""
    iterations: int
    """Number of evaluate-improve rounds, the last one being the round that changed nothing."""


# ---------------------------------------------------------------- backups


def q_from_v(mdp: MDP, V: np.ndarray) -> np.ndarray:
    """One Bellman backup: Q[s, a] = R[s, a] + gamma * sum_s' T[s, a, s'] V(s'), V(terminal) read as 0."""
    live_V = np.where(mdp.terminal, 0.0, np.asarray(V, dtype=np.float64))
    return mdp.R + mdp.gamma * (mdp.T @ live_V)


def bellman_residual(mdp: MDP, V: np.ndarray) -> float:
    """max over non-terminal s of |max_a (R + gamma T V)(s, a) - V(s)|; 0 exactly at V*."""
    live = ~mdp.terminal
    if not live.any():
        return 0.0
    backed_up = q_from_v(mdp, V).max(axis=1)
    return float(np.max(np.abs(backed_up - V)[live]))


def greedy_policy(Q: np.ndarray) -> np.ndarray:
    """argmax_a Q[s, a] per state; ties go to the lowest action index."""
    return np.argmax(np.asarray(Q), axis=1)


def greedy_policy_from_v(mdp: MDP, V: np.ndarray) -> np.ndarray:
    """The policy greedy with respect to one backup of V."""
    return greedy_policy(q_from_v(mdp, V))


def epsilon_greedy_policy(Q: np.ndarray, epsilon: float) -> np.ndarray:
    """(S, A) probabilities: epsilon / A on every action plus 1 - epsilon on argmax (lowest index on ties).

    The same distribution `common.mdp.tabular.epsilon_greedy` samples from.
    """
    Q = np.asarray(Q)
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon!r}")
    S, A = Q.shape
    probs = np.full((S, A), epsilon / A)
    probs[np.arange(S), greedy_policy(Q)] += 1.0 - epsilon
    return probs


def policy_matrix(mdp: MDP, policy: np.ndarray) -> np.ndarray:
    """A policy as (S, A) probabilities: a deterministic (S,) int policy becomes one-hot rows."""
    policy = np.asarray(policy)
    S, A = mdp.num_states, mdp.num_actions
    if policy.shape == (S,) and np.issubdtype(policy.dtype, np.integer):
        if ((policy < 0) | (policy >= A)).any():
            raise MDPError(f"policy has actions outside 0..{A - 1}")
        probs = np.zeros((S, A))
        probs[np.arange(S), policy] = 1.0
        return probs
    if policy.shape == (S, A):
        probs = policy.astype(np.float64)
        if (probs < 0).any() or (np.abs(probs.sum(axis=1) - 1.0) > PROB_ATOL).any():
            raise MDPError("a stochastic policy's rows must be probabilities summing to 1")
        return probs
    raise MDPError(
        f"policy must be an int array of shape {(S,)} or probabilities of shape {(S, A)}, got {policy.dtype} {policy.shape}"
    )


def _policy_model(mdp: MDP, policy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """P_pi[s, s'] and R_pi[s] of a policy."""
    probs = policy_matrix(mdp, policy)
    P = np.einsum("sa,sat->st", probs, mdp.T)
    r = np.einsum("sa,sa->s", probs, mdp.R)
    return P, r


# ---------------------------------------------------------------- control


def value_iteration(
    mdp: MDP, tol: float = 1e-10, max_iters: int = 100_000, V0: np.ndarray | None = None
) -> ValueIterationResult:
    """V <- max_a (R + gamma T V) from V0 (zeros) until max_s |V_new - V_old| < tol.

    The returned V is the last iterate, so its Bellman residual is below
    gamma * tol. Raises NotConvergedError after `max_iters` backups (values
    that grow without bound: gamma = 1 and a way to collect reward forever).
    """
    V = np.zeros(mdp.num_states) if V0 is None else np.array(V0, dtype=np.float64)
    V[mdp.terminal] = 0.0
    for k in range(1, max_iters + 1):
        V_new = q_from_v(mdp, V).max(axis=1)
        change = float(np.max(np.abs(V_new - V)))
        V = V_new
        if change < tol:
            return ValueIterationResult(V, q_from_v(mdp, V), k)
    raise NotConvergedError(f"value iteration: change still {change:.3g} >= tol {tol:g} after {max_iters} iterations")


def q_value_iteration(mdp: MDP, tol: float = 1e-10, max_iters: int = 100_000) -> tuple[np.ndarray, int]:
    """Q <- R + gamma T max_a' Q from zeros until max |Q_new - Q_old| < tol; returns (Q, iterations)."""
    Q = np.zeros((mdp.num_states, mdp.num_actions))
    for k in range(1, max_iters + 1):
        Q_new = q_from_v(mdp, Q.max(axis=1))
        change = float(np.max(np.abs(Q_new - Q)))
        Q = Q_new
        if change < tol:
            return Q, k
    raise NotConvergedError(f"Q-value iteration: change still {change:.3g} >= tol {tol:g} after {max_iters} iterations")


def proper_policy(mdp: MDP) -> np.ndarray:
    """A deterministic policy that reaches a terminal state from every state with probability 1.

    Each state takes an action that can move it one step closer (in the graph
    of possible transitions) to a terminal state. Raises MDPError when some
    state cannot reach any terminal state, whatever it does.
    """
    S = mdp.num_states
    policy = np.zeros(S, dtype=np.int64)
    reached = mdp.terminal.copy()
    possible = mdp.T > 0  # (S, A, S)
    while True:
        # States not yet reached that have an action with some chance of entering the reached set.
        hits = possible[:, :, reached].any(axis=2) & ~reached[:, None]
        frontier = hits.any(axis=1)
        if not frontier.any():
            break
        policy[frontier] = np.argmax(hits[frontier], axis=1)
        reached |= frontier
    if not reached.all():
        raise MDPError(f"states {np.flatnonzero(~reached).tolist()} cannot reach a terminal state")
    return policy


def policy_iteration(
    mdp: MDP, initial_policy: np.ndarray | None = None, max_iters: int = 1_000
) -> PolicyIterationResult:
    """Exact evaluation + greedy improvement until the policy stops changing.

    The initial policy defaults to all zeros when gamma < 1 and to
    `proper_policy(mdp)` when gamma = 1 (exact evaluation needs a proper
    policy there). An action changes only when another is better by more than
    IMPROVE_TOL, so ties cannot make the loop cycle.
    """
    if initial_policy is not None:
        policy = np.array(initial_policy, dtype=np.int64)
    elif mdp.gamma < 1.0:
        policy = np.zeros(mdp.num_states, dtype=np.int64)
    else:
        policy = proper_policy(mdp)
    states = np.arange(mdp.num_states)
    for k in range(1, max_iters + 1):
        V = evaluate_policy(mdp, policy)
        Q = q_from_v(mdp, V)
        best = greedy_policy(Q)
        better = Q[states, best] > Q[states, policy] + IMPROVE_TOL
        better &= ~mdp.terminal
        if not better.any():
            return PolicyIterationResult(policy, V, k)
        policy = np.where(better, best, policy)
    raise NotConvergedError(f"policy iteration: policy still changing after {max_iters} iterations")


class EpsilonGreedyResult(NamedTuple):
    greedy: np.ndarray
    """(S,) int, the greedy action of the best epsilon-greedy policy (terminal states: 0)."""
    Q: np.ndarray
    """(S, A) exact Q of that epsilon-greedy policy: SARSA's fixed point with this epsilon."""
    iterations: int
    """Number of evaluate-improve rounds, the last one being the round that changed nothing."""


def epsilon_greedy_policy_iteration(
    mdp: MDP, epsilon: float, initial_policy: np.ndarray | None = None, max_iters: int = 1_000
) -> EpsilonGreedyResult:
    """The best epsilon-greedy policy and its exact Q, by policy iteration over epsilon-greedy policies.

    This is what SARSA with a fixed epsilon converges to: a Q that equals
    Q^pi of the epsilon-greedy policy of itself (Q = q_of_policy(mdp,
    epsilon_greedy_policy(Q, epsilon))), which is not Q* when epsilon > 0.
    Each round evaluates the epsilon-greedy policy around the current greedy
    actions exactly and moves a greedy action only where another is better by
    more than IMPROVE_TOL; the epsilon-soft policy improvement theorem
    (Sutton & Barto, 5.4) makes every round at least as good, so it stops.
    The initial greedy actions default as in `policy_iteration`.
    """
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon!r}")
    if initial_policy is not None:
        greedy = np.array(initial_policy, dtype=np.int64)
    elif mdp.gamma < 1.0:
        greedy = np.zeros(mdp.num_states, dtype=np.int64)
    else:
        greedy = proper_policy(mdp)  # epsilon-soft around a proper policy is proper
    states = np.arange(mdp.num_states)
    uniform = np.full((mdp.num_states, mdp.num_actions), epsilon / mdp.num_actions)
    for k in range(1, max_iters + 1):
        probs = uniform.copy()
        probs[states, greedy] += 1.0 - epsilon
        Q = q_of_policy(mdp, probs)
        best = greedy_policy(Q)
        better = (Q[states, best] > Q[states, greedy] + IMPROVE_TOL) & ~mdp.terminal
        if not better.any():
            return EpsilonGreedyResult(greedy, Q, k)
        greedy = np.where(better, best, greedy)
    raise NotConvergedError(f"epsilon-greedy policy iteration: policy still changing after {max_iters} iterations")


# ---------------------------------------------------------------- prediction


def evaluate_policy(mdp: MDP, policy: np.ndarray) -> np.ndarray:
    """Exact V^pi by solving (I - gamma P_pi) V = R_pi over the non-terminal states.

    With gamma = 1 the system is singular exactly when the policy is improper
    (some state never reaches a terminal state); that raises
    ImproperPolicyError naming the states.
    """
    P, r = _policy_model(mdp, policy)
    live = np.flatnonzero(~mdp.terminal)
    V = np.zeros(mdp.num_states)
    if len(live) == 0:
        return V
    P_live = P[np.ix_(live, live)]
    if mdp.gamma == 1.0:
        stuck = _never_terminating(P_live)
        if stuck.any():
            raise ImproperPolicyError(
                f"policy evaluation with gamma = 1 has no unique solution: under this policy "
                f"states {live[stuck].tolist()} never reach a terminal state (an improper policy); "
                "use gamma < 1 or a policy that terminates from every state"
            )
    A = np.eye(len(live)) - mdp.gamma * P_live
    try:
        V[live] = np.linalg.solve(A, r[live])
    except np.linalg.LinAlgError as e:  # not expected after the check above; kept for a clear message
        raise ImproperPolicyError(f"policy evaluation: singular system (I - gamma P_pi): {e}") from None
    return V


def _never_terminating(P_live: np.ndarray) -> np.ndarray:
    """Mask of states from which the sub-stochastic chain P_live never leaks (to a terminal state)."""
    reaches = P_live.sum(axis=1) < 1.0 - 1e-12  # leaks mass to a terminal state in one step
    positive = P_live > 0
    while True:
        grown = reaches | positive[:, reaches].any(axis=1)
        if (grown == reaches).all():
            break
        reaches = grown
    return ~reaches


def iterative_policy_evaluation(
    mdp: MDP, policy: np.ndarray, tol: float = 1e-10, max_iters: int = 100_000
) -> tuple[np.ndarray, int]:
    """V <- R_pi + gamma P_pi V from zeros until max |V_new - V_old| < tol; returns (V, iterations)."""
    P, r = _policy_model(mdp, policy)
    live = ~mdp.terminal
    V = np.zeros(mdp.num_states)
    for k in range(1, max_iters + 1):
        V_new = np.where(live, r + mdp.gamma * (P @ np.where(live, V, 0.0)), 0.0)
        change = float(np.max(np.abs(V_new - V)))
        V = V_new
        if change < tol:
            return V, k
    raise NotConvergedError(f"policy evaluation: change still {change:.3g} >= tol {tol:g} after {max_iters} iterations")


def q_of_policy(mdp: MDP, policy: np.ndarray) -> np.ndarray:
    """Exact Q^pi (S, A) of a deterministic or stochastic policy (e.g. epsilon_greedy_policy(Q, eps))."""
    return q_from_v(mdp, evaluate_policy(mdp, policy))


def reachable_states(mdp: MDP, starts: np.ndarray) -> np.ndarray:
    """(S,) bool: the states some policy can reach from the `starts` (a state mask or index array).

    A learner only ever updates these, so its distance to an exact answer is
    measured over them (e.g. Taxi's states with the passenger already at the
    destination, or CliffWalking's cliff cells, are never visited).
    """
    reached = np.zeros(mdp.num_states, dtype=bool)
    reached[np.asarray(starts)] = True
    possible: NDArray[np.bool_] = np.any(mdp.T > 0, axis=1)  # (S, S'): some action can move s to s'
    while True:
        grown = reached | possible[reached].any(axis=0)
        if (grown == reached).all():
            return reached
        reached = grown


# ---------------------------------------------------------------- test models


def random_mdp(
    num_states: int,
    num_actions: int,
    rng: np.random.Generator,
    gamma: float = 0.9,
    num_terminal: int = 0,
    concentration: float = 0.5,
) -> MDP:
    """A random MDP for property tests: Dirichlet(concentration) transition rows, rewards U(-1, 1).

    The last `num_terminal` states are terminal. Every transition row gives
    every state positive probability, so with num_terminal >= 1 every policy
    is proper and gamma = 1 is allowed.
    """
    if not 0 <= num_terminal < num_states:
        raise ValueError(f"num_terminal must be in 0..{num_states - 1}, got {num_terminal}")
    T = rng.dirichlet(np.full(num_states, concentration), size=(num_states, num_actions))
    T = np.maximum(T, 1e-12)
    T /= T.sum(axis=2, keepdims=True)
    R = rng.uniform(-1.0, 1.0, size=(num_states, num_actions))
    terminal = np.zeros(num_states, dtype=bool)
    terminal[num_states - num_terminal :] = True
    for t in np.flatnonzero(terminal):
        T[t] = 0.0
        T[t, :, t] = 1.0
        R[t] = 0.0
    return MDP(T, R, terminal, gamma)
