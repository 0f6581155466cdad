"""An env's exact model: its MDP, the observation of every state and Q*, to
measure a learned Q-function against (max |Q - Q*|, greedy optimality)."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from common.mdp.planning import MDP


class ExactModel(NamedTuple):
    """An env's exact MDP, its non-terminal observations and Q*."""

    mdp: MDP
    observations: np.ndarray
    """(k, num_states) float32, the one-hot observation of every non-terminal state."""
    states: np.ndarray
    """(k,) the state index of each row of `observations`."""
    q_star: np.ndarray
    """(num_states, num_actions) optimal action values (value iteration to 1e-10)."""

    def q_error(self, q_fn: Callable[[np.ndarray], np.ndarray]) -> float:
        """max over non-terminal states s and actions a of |q_fn(obs(s))[a] - Q*(s, a)|.

        q_fn maps a (k, num_states) batch of observations to (k, num_actions) Q-values.
        """
        q = np.asarray(q_fn(self.observations), dtype=np.float64)
        expected = self.q_star[self.states]
        if q.shape != expected.shape:
            raise ValueError(f"q_fn returned shape {q.shape}, expected {expected.shape}")
        return float(np.max(np.abs(q - expected)))

    def greedy_is_optimal(self, q_fn: Callable[[np.ndarray], np.ndarray], tol: float = 1e-9) -> bool:
        """Whether argmax_a q_fn(obs(s))[a] is an optimal action (Q* within tol of V*) in every non-terminal state.

        Exit cells, where every action is the same exit action, always pass.
        """
        greedy = np.asarray(q_fn(self.observations)).argmax(axis=1)
        q_star = self.q_star[self.states]
        chosen = q_star[np.arange(len(self.states)), greedy]
        return bool((chosen >= q_star.max(axis=1) - tol).all())
