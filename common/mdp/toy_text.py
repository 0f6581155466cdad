"""Exact MDPs of Gymnasium's toy-text envs (FrozenLake, CliffWalking, Taxi) from their transition tables. More: docs/modules.md."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from common.mdp.planning import MDP


class NoTransitionTableError(ValueError):
    """An env without a usable transition table (no `P`, or one of the wrong shape)."""


def transition_table_of(env: Any) -> Sequence | Mapping:
    """The env's `unwrapped.P`, or NoTransitionTableError saying why there is none."""
    P = getattr(getattr(env, "unwrapped", env), "P", None)
    if not isinstance(P, (Mapping, Sequence)) or len(P) == 0:
        raise NoTransitionTableError("the env exposes no transition table (env.unwrapped.P)")
    return P


def initial_states(env: Any, num_states: int) -> np.ndarray:
    """The states an episode can start in: where `unwrapped.initial_state_distrib` is positive (all, without one)."""
    isd = getattr(getattr(env, "unwrapped", env), "initial_state_distrib", None)
    try:
        isd = np.asarray(isd, dtype=np.float64)
    except (TypeError, ValueError):
        isd = None
    if isd is None or isd.shape != (num_states,) or not (isd > 0).any():
        return np.arange(num_states)
    return np.flatnonzero(isd > 0)


def transition_table_mdp(P: Sequence | Mapping, gamma: float, num_actions: int | None = None) -> MDP:
    """The exact MDP of a toy-text transition table: S + 1 states, the last one the absorbing terminal.

    States are 0..len(P)-1; actions 0..num_actions-1 (default: the first
    state's count). Raises NoTransitionTableError when an entry is not a
    list of (probability, next_state, reward, terminated) with next states in
    range; MDPError (from MDP) when a row's probabilities do not sum to 1.
    """
    S = len(P)
    A = len(P[0]) if num_actions is None else num_actions
    terminal = S
    T = np.zeros((S + 1, A, S + 1))
    R = np.zeros((S + 1, A))
    try:
        for s in range(S):
            for a in range(A):
                for p, s2, r, done in P[s][a]:
                    s2 = int(s2)
                    if not 0 <= s2 < S:
                        raise NoTransitionTableError(f"P[{s}][{a}] moves to state {s2}, outside 0..{S - 1}")
                    T[s, a, terminal if done else s2] += float(p)
                    R[s, a] += float(p) * float(r)
    except (KeyError, IndexError, TypeError, ValueError) as e:
        if isinstance(e, NoTransitionTableError):
            raise
        raise NoTransitionTableError(
            f"P is not a table of [(probability, next_state, reward, terminated), ...] per state and action: {e!r}"
        ) from None
    T[terminal, :, terminal] = 1.0
    is_terminal = np.zeros(S + 1, dtype=bool)
    is_terminal[terminal] = True
    return MDP(T, R, is_terminal, gamma)
