"""`Evaluator`: episodes of the newest weights at the run's measure (run.eval_epsilon). More: docs/modules.md."""

from __future__ import annotations

import queue
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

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


@dataclass(frozen=True)
class Version:
    """The weights one evaluation plays: taken from the inbox together, so an
    evaluation that runs while newer weights arrive keeps its own."""

    net: QFunction
    number: int
    payload: bytes | None  # the wire form, handed on with a result worth keeping


@dataclass
class Seat:
    """What one evaluation plays on: its screening's vector env and view, its
    confirmation's (made at its first), and its exploration's generator.
    Evaluations in flight at once (run.eval_concurrency) each have their own;
    a confirmation played beside its screening explores from a generator of
    its own (two threads never share one)."""

    env: gym.vector.VectorEnv
    view: FrameStacker | VectorObs
    rng: np.random.Generator
    confirm_rng: np.random.Generator
    confirm: tuple[gym.vector.VectorEnv, FrameStacker | VectorObs] | None = field(default=None)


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
        confirm_best: bool = False,
        concurrency: int = 1,
        early_confirmation: bool = False,
    ):
        self.spec, self.episodes, self.epsilon, self.period_s = spec, episodes, epsilon, period_s
        # Evaluations of successive versions in flight at once (run.eval_concurrency), and whether each plays its
        # confirmation beside its screening (run.early_confirmation): both for envs whose steps wait, not compute.
        self.concurrency, self.early_confirmation = concurrency, early_confirmation
        self.exact = exact  # the env's exact model, when it has one: Q* to compare with
        self.target_return, self.target_q_error = target_return, target_q_error
        # An exact model's criterion does not depend on episodes: nothing to confirm.
        self.confirm_episodes = 0 if exact is not None else confirm_episodes
        # run.confirm_best: a screening below the target that beats the kept score is confirmed too, so what is
        # kept is ranked on confirm_episodes episodes (the best of many 20-episode screenings is a lucky one).
        self.confirm_best = confirm_best
        self._env_config = env
        first_env = make_vec(env, episodes, evaluation=True)
        self.obs_spec = obs_spec_for(env, first_env.single_observation_space)
        self._max_steps = eval_step_cap(env.id)  # the env family's cap on an episode
        self.confirmations = 0
        self._best_rank: tuple[bool, float] | None = None  # of the results that carried weights
        self._seed = seed
        self._free_seats: queue.SimpleQueue[Seat] = queue.SimpleQueue()
        self._seats_made = 0
        self._free_seats.put(self._seat(first_env))
        self._confirmer = ThreadPoolExecutor(concurrency, "qfleet-confirm") if early_confirmation else None
        self._latest: Version | None = None  # the newest weights taken, with their number and wire form
        self._inbox = WeightsInbox(spec)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._results: list[dict] = []
        self.evaluations = 0
        self.env_steps = 0

    def _seat(self, env: gym.vector.VectorEnv | None = None) -> Seat:
        """A new seat (the first from the seed as one evaluator's generator
        always was, the others from [seed, their number])."""
        n, self._seats_made = self._seats_made, self._seats_made + 1
        rng = np.random.default_rng(self._seed if n == 0 else [self._seed, n])
        return Seat(
            env=env or make_vec(self._env_config, self.episodes, evaluation=True),
            view=observation_view(self.obs_spec, self.episodes, keep_frames=False),
            rng=rng,
            confirm_rng=np.random.default_rng([self._seed, n, 1]) if self.early_confirmation else rng,
        )

    def _take_seat(self) -> Seat:
        try:
            return self._free_seats.get_nowait()
        except queue.Empty:
            return self._seat()  # fewer than `concurrency` seats made: run() never has more evaluations in flight

    def _apply_pending_weights(self) -> bool:
        net = self._inbox.take()
        if net is None:
            return False
        self._latest = Version(net, self.version, self._inbox.payload)
        return True

    def evaluate(self) -> dict:
        """A screening evaluation of the current weights (one episode on each
        copy, at the run's epsilon), confirmed on fresh episodes when it
        reaches the target. A result records `greedy_mean_return` where it
        knows it: always at epsilon 0 (its own episodes), and in a confirmation
        at any epsilon (greedy episodes played beside)."""
        self._apply_pending_weights()
        if self._latest is None:
            raise RuntimeError("evaluator: no weights yet (call set_weights first)")
        return self._evaluate(self._latest)

    def _evaluate(self, version: Version) -> dict:
        """evaluate() of `version`, on a seat of its own (run() may have others in flight)."""
        seat = self._take_seat()
        try:
            return self._judge(version, seat)
        finally:
            self._free_seats.put(seat)

    def _judge(self, version: Version, seat: Seat) -> dict:
        started_at = time.time()
        with self._lock:
            seed = env_seed(self._seed + self.evaluations)
            self.evaluations += 1
        early = self._start_confirmation(version, seat)
        result = {
            "policy_version": version.number,
            **self._play(version.net, seat.env, seat.view, seed, self.epsilon, seat.rng),
            "epsilon": self.epsilon,
            "started": started_at,  # when this version was handed to the evaluation
            "time": time.time(),
        }
        if self.epsilon == 0:
            result["greedy_mean_return"] = result["mean_return"]
        if self.exact is not None:
            q_of = self._exact_q_fn(version.net)
            result["q_error"] = self.exact.q_error(q_of)
            result["policy_matches_optimal"] = self.exact.greedy_is_optimal(q_of)
        passed = reaches_target(result, self.target_return, self.target_q_error)
        # An early confirmation is played to its end either way (its seat's confirmation env is busy until then).
        confirmation = early.result() if early is not None else None
        if (passed or self.confirm_best) and self.confirm_episodes > 0:
            with self._lock:
                worth = self._worth_confirming(result, passed)
            if worth:
                result["confirmation"] = confirmation or self._confirm(version, seat)
                result["time"] = max(result["time"], result["confirmation"]["time"])
                passed = reaches_target(result["confirmation"], self.target_return, self.target_q_error)
            else:
                passed = False  # not confirmed: the run is solved already, or keeps a better policy
        result["solved"] = passed
        with self._lock:
            if self._best_rank is None or rank(result) > self._best_rank:
                self._best_rank = rank(result)
                result["weights"] = version.payload
            self._results.append(result)
        return result

    def _start_confirmation(self, version: Version, seat: Seat) -> Future[dict] | None:
        """With run.early_confirmation, the confirmation's episodes start with
        the screening's, in a second thread: on an env whose steps wait, both
        take one episode's length, not two; what they cost is its env steps
        for every screening, kept or not (its seeds are fresh either way)."""
        if self._confirmer is None or self.confirm_episodes == 0 or self.exact is not None:
            return None
        return self._confirmer.submit(self._confirm, version, seat)

    def _worth_confirming(self, result: dict, at_target: bool) -> bool:
        """Once a version is confirmed (a run that trains on past its target),
        a later one is confirmed only if its screening beats that version's
        confirmation: 100 episodes of a long game take seconds of the
        collector's process, and one that scores lower cannot be kept. With
        confirm_best a screening below the target (not `at_target`) is worth it
        likewise when it beats the kept score (the first one always)."""
        if self._best_rank is None:
            return True
        confirmed_best, score = self._best_rank
        if at_target:
            return not confirmed_best or result["mean_return"] > score
        return self.confirm_best and result["mean_return"] > score

    def _confirm(self, version: Version, seat: Seat) -> dict:
        """The same version on confirm_episodes fresh episodes at the run's
        epsilon, which decide; above epsilon 0 also greedily, from the same
        reset seeds, for the greedy score reported beside. Greedy episodes
        are played here only, not in every screening: a screening runs beside
        training on the same cores (a 20-episode one of Freeway, 2,500 steps
        an episode, costs about 2.3 s of a core every eval_period_s), while a
        confirmation runs only when a screening reaches the target."""
        if seat.confirm is None:
            seat.confirm = (
                make_vec(self._env_config, self.confirm_episodes, evaluation=True),
                observation_view(self.obs_spec, self.confirm_episodes, keep_frames=False),
            )
        env, view = seat.confirm
        with self._lock:
            seed = env_seed(self._seed + CONFIRM_SEED_OFFSET + self.confirmations * self.confirm_episodes)
            self.confirmations += 1
        confirmation = {
            "policy_version": version.number,
            **self._play(version.net, env, view, seed, self.epsilon, seat.confirm_rng),
            "epsilon": self.epsilon,
        }
        if self.epsilon == 0:
            greedy = confirmation
        else:
            greedy = self._play(version.net, env, view, seed, 0.0, seat.confirm_rng)
            confirmation["greedy_eval_s"] = greedy["eval_s"]
        confirmation["greedy_mean_return"] = greedy["mean_return"]
        confirmation["greedy_min_return"] = greedy["min_return"]
        confirmation["time"] = time.time()
        return confirmation

    def _play(
        self,
        net: QFunction,
        env: gym.vector.VectorEnv,
        view: FrameStacker | VectorObs,
        seed: int,
        epsilon: float,
        rng: np.random.Generator,
    ) -> dict:
        """One episode on each of env's copies (reset with `seed`: a vector
        env seeds its copies seed, seed + 1, ...) at `epsilon`; their returns' summary."""
        start = time.perf_counter()
        raw, _ = env.reset(seed=seed)
        episodes = play(env, view, net, raw, epsilon, rng, self._max_steps)
        with self._lock:
            self.env_steps += episodes.steps
        returns = episodes.returns
        return {
            "mean_return": float(returns.mean()),
            "min_return": float(returns.min()),
            "episodes": len(returns),
            "seed": seed,
            "eval_s": time.perf_counter() - start,
        }

    def _exact_q_fn(self, net: QFunction) -> QFunction:
        """Q of the exact model's observations, made into network inputs as the
        env's own observations are (a pixel world's images to CHW stacks)."""
        exact = self.exact
        assert exact is not None  # _judge()'s: an exact model
        view = observation_view(self.obs_spec, len(exact.observations), keep_frames=False)
        view.reset(exact.observations)
        inputs = view.net_input()
        return lambda _observations: net(inputs)

    def run(self) -> None:
        """Evaluate every new weights version (at most one per period, and at
        most `concurrency` at once, each in a thread of its own) until stop().
        An evaluation's error is raised here, in the thread that is watched."""
        self._stop.clear()
        last = 0.0
        pool = ThreadPoolExecutor(self.concurrency, "qfleet-eval")
        in_flight: set[Future[dict]] = set()
        try:
            while not self._stop.is_set():
                for done in [f for f in in_flight if f.done()]:
                    in_flight.discard(done)
                    done.result()
                ready = len(in_flight) < self.concurrency and time.monotonic() - last >= self.period_s
                if ready and self._apply_pending_weights():
                    last = time.monotonic()
                    assert self._latest is not None  # just taken
                    in_flight.add(pool.submit(self._evaluate, self._latest))
                else:
                    self._stop.wait(0.01)
        finally:
            # Evaluations still playing end on their own; stop() does not wait for them.
            pool.shutdown(wait=False, cancel_futures=True)

    def stop(self) -> None:
        # The confirmer's threads stay: an evaluate() after stop() (a later run()) may still confirm early.
        self._stop.set()

    def results(self) -> list[dict]:
        """Results since the last call (drained)."""
        with self._lock:
            out, self._results = self._results, []
        return out
