"""`play`: one episode on each of a vector env's copies, ε-greedy on a Q-function, at most `cap` steps:
the one episode player of the evaluator (actors/evaluator.py) and of qfleet eval (deploy/tools/evaluate.py)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from actors.observations import FrameStacker, VectorObs
from actors.policy import epsilon_greedy
from common.nets import QFunction

# watch(raw, counted, ended, returns), after every step: the new observations,
# the copies whose episode took that step, those whose episode ended at it, the returns so far.
Watch = Callable[[Any, np.ndarray, np.ndarray, np.ndarray], None]


@dataclass
class Episodes:
    returns: np.ndarray  # the env's own rewards summed: an evaluation reports the game's score
    lengths: np.ndarray  # steps
    capped: np.ndarray  # still running at the cap

    @property
    def steps(self) -> int:
        return int(self.lengths.sum())


def play(
    vec: gym.vector.VectorEnv,
    view: FrameStacker | VectorObs,
    q: QFunction,
    raw: Any,
    epsilon: float,
    rng: np.random.Generator | Sequence[np.random.Generator | None],
    cap: int,
    count: int | None = None,
    watch: Watch | None = None,
) -> Episodes:
    """One episode on each of vec's first `count` copies (all by default; any
    others step unseen), from `raw`, the observations of vec's reset; each
    action ε-greedy (actors.policy.epsilon_greedy, with `rng`) on q of the
    view's network input. An episode still running after `cap` steps is cut there."""
    copies = vec.num_envs
    n = copies if count is None else count
    view.reset(raw)
    returns, lengths = np.zeros(copies), np.zeros(copies, np.int64)
    running = np.arange(copies) < n
    ended = np.zeros(copies, dtype=bool)
    for _ in range(cap):
        action = epsilon_greedy(q(view.net_input()), epsilon, rng, running)
        raw, reward, terminated, truncated, _ = vec.step(action)
        view.step(raw, ended)  # a copy that ended last step starts its stack afresh (next-step autoreset)
        ended = terminated | truncated
        returns += np.where(running, reward, 0.0)
        lengths += running
        if watch is not None:
            watch(raw, running, ended, returns)
        running &= ~ended
        if not running.any():
            break
    return Episodes(returns[:n], lengths[:n], running[:n].copy())
