"""`Evaluator`: episodes of the newest weights at the run's measure (run.eval_epsilon). More: docs/modules.md."""

from __future__ import annotations

import threading
import time

import gymnasium as gym
import numpy as np

from actors.observations import FrameStacker, VectorObs, observation_view
from actors.player import play
from actors.policy import WeightsConsumer, WeightsInbox
from common.config import EnvConfig
from common.envs import env_seed, eval_step_cap, make_vec, obs_spec_for
from common.mdp.exact import ExactModel
from common.nets import NetSpec, QFunction

# Confirmations reset their copies from here on (screening ones from the
# evaluator's seed + their count): the two never share an episode.
CONFIRM_SEED_OFFSET = 1_000_000


def reaches_target(result: dict, target_return: float, target_q_error: float) -> bool:
    """The solve criterion of one evaluation. An env with an exact model is
    solved when Q is close to Q* and the greedy policy optimal everywhere (its
    returns are noisy, its q_error is not); any other when the mean return
    (at the evaluation's epsilon, the run's measure) reaches the target."""
    if "q_error" in result:
        return result["q_error"] < target_q_error and bool(result["policy_matches_optimal"])
    return result["mean_return"] >= target_return


def confirmed(result: dict) -> bool:
    """Whether an evaluation solves the run: its confirmation reached the
    target (or, with no confirmation to run, the screening one did)."""
    return bool(result.get("solved"))


def rank(result: dict) -> tuple[bool, float]:
    """How good the evaluated policy is, to keep the best: a confirmed one
    beats any that is not; then the confirmation's mean, else -q_error for an
    exact model, else the screening mean. The means are at the run's measure
    (run.eval_epsilon), never the greedy ones reported beside: a policy is
    kept for the score it is judged by."""
    if "q_error" in result:
        return confirmed(result), -float(result["q_error"])
    # A confirmation that fell short still measured the version on more episodes than its (lucky) screening.
    confirmation = result.get("confirmation")
    if confirmation is not None:
        return confirmed(result), float(confirmation["mean_return"])
    return confirmed(result), float(result["mean_return"])


class Evaluator(WeightsConsumer):
    def __init__(
        self,
        env: EnvConfig,
        spec: NetSpec,
        episodes: int,
        epsilon: float,
        seed: int,
        period_s: float = 0.0,
        exact: ExactModel | None = None,
        target_return: float = float("inf"),
        target_q_error: float = 0.0,
        confirm_episodes: int = 0,
    ):
        self.spec, self.episodes, self.epsilon, self.period_s = spec, episodes, epsilon, period_s
        self.exact = exact  # the env's exact model, when it has one: Q* to compare with
        self.target_return, self.target_q_error = target_return, target_q_error
        # An exact model's criterion does not depend on episodes: nothing to confirm.
        self.confirm_episodes = 0 if exact is not None else confirm_episodes
        self._env_config = env
        self._env = make_vec(env, episodes, evaluation=True)
        self._confirm_env: gym.vector.VectorEnv | None = None  # made at the first confirmation
        self.obs_spec = obs_spec_for(env, self._env.single_observation_space)
        self._view = observation_view(self.obs_spec, episodes, keep_frames=False)
        self._max_steps = eval_step_cap(env.id)  # the env family's cap on an episode
        self.confirmations = 0
        self._best_rank: tuple[bool, float] | None = None  # of the results that carried weights
        self._rng = np.random.default_rng(seed)
        self._seed = seed
        self._net: QFunction | None = None
        self._inbox = WeightsInbox(spec)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._results: list[dict] = []
        self.evaluations = 0
        self.env_steps = 0

    def _apply_pending_weights(self) -> bool:
        net = self._inbox.take()
        if net is None:
            return False
        self._net = net
        return True

    def evaluate(self) -> dict:
        """A screening evaluation of the current weights (one episode on each
        copy, at the run's epsilon), confirmed on fresh episodes when it
        reaches the target. A result records `greedy_mean_return` where it
        knows it: always at epsilon 0 (its own episodes), and in a confirmation
        at any epsilon (greedy episodes played beside)."""
        self._apply_pending_weights()
        if self._net is None:
            raise RuntimeError("evaluator: no weights yet (call set_weights first)")
        started_at = time.time()
        seed = env_seed(self._seed + self.evaluations)
        result = {
            "policy_version": self.version,
            **self._play(self._env, self._view, seed, self.epsilon),
            "epsilon": self.epsilon,
            "started": started_at,  # when this version was handed to the evaluation
            "time": time.time(),
        }
        if self.epsilon == 0:
            result["greedy_mean_return"] = result["mean_return"]
        self.evaluations += 1
        if self.exact is not None:
            q_of = self._exact_q_fn()
            result["q_error"] = self.exact.q_error(q_of)
            result["policy_matches_optimal"] = self.exact.greedy_is_optimal(q_of)
        passed = reaches_target(result, self.target_return, self.target_q_error)
        if passed and self.confirm_episodes > 0:
            if self._worth_confirming(result):
                result["confirmation"] = self._confirm()
                result["time"] = result["confirmation"]["time"]
                passed = reaches_target(result["confirmation"], self.target_return, self.target_q_error)
            else:
                passed = False  # not confirmed: the run is solved already, by a better policy
        result["solved"] = passed
        if self._best_rank is None or rank(result) > self._best_rank:
            self._best_rank = rank(result)
            result["weights"] = self._inbox.payload
        with self._lock:
            self._results.append(result)
        return result

    def _worth_confirming(self, result: dict) -> bool:
        """Once a version is confirmed (a run that trains on past its target),
        a later one is confirmed only if its screening beats that version's
        confirmation: 100 episodes of a long game take seconds of the
        collector's process, and one that scores lower cannot be kept."""
        confirmed_best, score = self._best_rank or (False, 0.0)
        return not confirmed_best or result["mean_return"] > score

    def _confirm(self) -> dict:
        """The same version on confirm_episodes fresh episodes at the run's
        epsilon, which decide; above epsilon 0 also greedily, from the same
        reset seeds, for the greedy score reported beside. Greedy episodes
        are played here only, not in every screening: a screening runs beside
        training on the same cores (a 20-episode one of Freeway, 2,500 steps
        an episode, costs about 2.3 s of a core every eval_period_s), while a
        confirmation runs only when a screening reaches the target."""
        if self._confirm_env is None:
            self._confirm_env = make_vec(self._env_config, self.confirm_episodes, evaluation=True)
            self._confirm_view = observation_view(self.obs_spec, self.confirm_episodes, keep_frames=False)
        seed = env_seed(self._seed + CONFIRM_SEED_OFFSET + self.confirmations * self.confirm_episodes)
        self.confirmations += 1
        confirmation = {
            "policy_version": self.version,
            **self._play(self._confirm_env, self._confirm_view, seed, self.epsilon),
            "epsilon": self.epsilon,
        }
        if self.epsilon == 0:
            greedy = confirmation
        else:
            greedy = self._play(self._confirm_env, self._confirm_view, seed, 0.0)
            confirmation["greedy_eval_s"] = greedy["eval_s"]
        confirmation["greedy_mean_return"] = greedy["mean_return"]
        confirmation["greedy_min_return"] = greedy["min_return"]
        confirmation["time"] = time.time()
        return confirmation

    def _play(self, env: gym.vector.VectorEnv, view: FrameStacker | VectorObs, seed: int, epsilon: float) -> dict:
        """One episode on each of env's copies (reset with `seed`: a vector
        env seeds its copies seed, seed + 1, ...) at `epsilon`; their returns' summary."""
        net = self._net
        assert net is not None  # evaluate() made sure of weights
        start = time.perf_counter()
        raw, _ = env.reset(seed=seed)
        episodes = play(env, view, net, raw, epsilon, self._rng, self._max_steps)
        self.env_steps += episodes.steps
        returns = episodes.returns
        return {
            "mean_return": float(returns.mean()),
            "min_return": float(returns.min()),
            "episodes": len(returns),
            "seed": seed,
            "eval_s": time.perf_counter() - start,
        }

    def _exact_q_fn(self) -> QFunction:
        """Q of the exact model's observations, made into network inputs as the
        env's own observations are (a pixel world's images to CHW stacks)."""
        exact, net = self.exact, self._net
        assert exact is not None and net is not None  # evaluate()'s: an exact model, and weights
        view = observation_view(self.obs_spec, len(exact.observations), keep_frames=False)
        view.reset(exact.observations)
        inputs = view.net_input()
        return lambda _observations: net(inputs)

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
