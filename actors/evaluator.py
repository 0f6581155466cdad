"""`Evaluator`: greedy episodes on the newest weights.

For an env with an exact model (qfleet's tabular envs) each result also
carries q_error (max over non-terminal states and actions of |Q - Q*|) and
whether the greedy policy is optimal everywhere.

One evaluation runs `episodes` env copies side by side, each for exactly one
episode, with ε (at most 0.01) and one batched forward pass per step. The
eval return is the mean of those episodes' returns.

    evaluator.set_weights(payload)
    result = evaluator.evaluate()      # {"policy_version", "mean_return", ...}
    evaluator.run()                    # evaluate each new version until stop()
"""

from __future__ import annotations

import threading
import time

import numpy as np

from common.config import EnvConfig
from actors.policy import WeightsInbox, epsilon_greedy
from actors.observations import observation_view
from common.atari import is_atari
from common.envs import env_seed, make_vec, max_episode_steps, obs_spec_for
from common.mdp.gridworld import ExactModel
from common.nets import NetSpec

# For envs without a time limit: an evaluation never runs longer than this
# (an Atari game is capped by its vector env at 108,000 frames: 27,000 steps).
MAX_EVAL_STEPS = 10_000
ATARI_EVAL_STEPS = 27_000


def eval_step_cap(env_id: str) -> int:
    """The most steps one evaluation episode runs: the env's own limit (at most
    MAX_EVAL_STEPS), else 27,000 for Atari (30 minutes of play), else MAX_EVAL_STEPS."""
    limit = max_episode_steps(env_id)
    if limit:
        return min(limit, MAX_EVAL_STEPS)
    return ATARI_EVAL_STEPS if is_atari(env_id) else MAX_EVAL_STEPS


class Evaluator:
    def __init__(
        self,
        env: EnvConfig,
        spec: NetSpec,
        episodes: int,
        epsilon: float,
        seed: int,
        period_s: float = 0.0,
        exact: ExactModel | None = None,
    ):
        self.spec, self.episodes, self.epsilon, self.period_s = spec, episodes, epsilon, period_s
        self.exact = exact  # the env's exact model, when it has one: Q* to compare with
        self._env = make_vec(env, episodes, evaluation=True)
        self.obs_spec = obs_spec_for(env, self._env.single_observation_space)
        self._view = observation_view(self.obs_spec, episodes, keep_frames=False)
        self._max_steps = eval_step_cap(env.id)
        self._rng = np.random.default_rng(seed)
        self._seed = seed
        self._net: object | None = None
        self._inbox = WeightsInbox(spec)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._results: list[dict] = []
        self.evaluations = 0
        self.env_steps = 0

    def set_weights(self, payload: bytes) -> None:
        self._inbox.put(payload)

    @property
    def version(self) -> int:
        return self._inbox.version

    def _apply_pending_weights(self) -> bool:
        net = self._inbox.take()
        if net is None:
            return False
        self._net = net
        return True

    def evaluate(self) -> dict:
        """One episode on each copy with the current weights."""
        self._apply_pending_weights()
        if self._net is None:
            raise RuntimeError("evaluator: no weights yet (call set_weights first)")
        start, started_at = time.perf_counter(), time.time()
        raw, _ = self._env.reset(seed=env_seed(self._seed + self.evaluations))
        self._view.reset(raw)
        returns = np.zeros(self.episodes)
        running = np.ones(self.episodes, dtype=bool)
        ended = np.zeros(self.episodes, dtype=bool)
        for _ in range(self._max_steps):
            action = epsilon_greedy(self._net(self._view.net_input()), self.epsilon, self._rng)
            raw, reward, terminated, truncated, _ = self._env.step(action)
            self._view.step(raw, ended)
            ended = terminated | truncated
            returns += np.where(running, reward, 0.0)  # the env's own reward: an evaluation reports the game's score
            self.env_steps += int(running.sum())
            running &= ~(terminated | truncated)
            if not running.any():
                break
        self.evaluations += 1
        result = {
            "policy_version": self.version,
            "mean_return": float(returns.mean()),
            "min_return": float(returns.min()),
            "eval_s": time.perf_counter() - start,
            "started": started_at,  # when this version was handed to the evaluation
            "time": time.time(),
        }
        if self.exact is not None:
            q_of = self._exact_q_fn()
            result["q_error"] = self.exact.q_error(q_of)
            result["policy_matches_optimal"] = self.exact.greedy_is_optimal(q_of)
        with self._lock:
            self._results.append(result)
        return result

    def _exact_q_fn(self):
        """Q of the exact model's observations, made into network inputs as the
        env's own observations are (a pixel world's images to CHW stacks)."""
        view = observation_view(self.obs_spec, len(self.exact.observations), keep_frames=False)
        view.reset(self.exact.observations)
        inputs = view.net_input()
        return lambda _observations: self._net(inputs)

    def run(self) -> None:
        """Evaluate every new weights version (at most one per period) until stop()."""
        self._stop.clear()
        last = 0.0
        while not self._stop.is_set():
            ready = time.monotonic() - last >= self.period_s
            if ready and self._apply_pending_weights():
                last = time.monotonic()
                self.evaluate()
            else:
                self._stop.wait(0.01)

    def stop(self) -> None:
        self._stop.set()

    def results(self) -> list[dict]:
        """Results since the last call (drained)."""
        with self._lock:
            out, self._results = self._results, []
        return out
