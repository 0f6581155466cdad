"""`Collector`: ε-greedy experience collection over K env copies. More: docs/modules.md."""

from __future__ import annotations

import json
import os
import threading
import time
import traceback
from collections import deque

import numpy as np

from actors.nstep import NStepAssembler
from actors.observations import observation_view
from actors.policy import BlockExplorer, WeightsConsumer, WeightsInbox
from common.batch import COLUMNS, FrameChunk, TransitionBatch
from common.config import ActorsConfig, EnvConfig
from common.envs import env_seed, make_vec, obs_spec_for
from common.interfaces import BatchSink
from common.metrics import Timers
from common.nets import NetSpec, QFunction
from common.schedules import apex_epsilon, linear_decay
from common.spaces import ObsSpec

# The seed sequence's second word for a noisy network's acting noise (the first is the collector's seed).
NOISE_STREAM = 1

# How long run() waits for the learner's first weights before giving up.
FIRST_WEIGHTS_TIMEOUT_S = 120.0
# Vector steps between looks at the weights inbox (a lock and a None check),
# or WEIGHTS_CHECK_S, whichever comes first: at 10 ms a step 32 steps are
# a third of a second, tens of updates when many collectors feed the learner.
WEIGHTS_CHECK_STEPS = 32
WEIGHTS_CHECK_S = 0.02
# How long run() waits before offering a refused chunk again.
REFUSED_INSERT_WAIT_S = 0.005
# Env failures in a row (no complete chunk in between) before run() gives up.
MAX_ENV_RESTARTS = 3


class EnvFailure(RuntimeError):
    """The env kept raising in step() or reset(): the message names it and the error."""


class _EnvRaised(Exception):
    """An exception from the env's own step() or reset(), wrapped to tell it from ours."""


def _estimated_bytes(spec: ObsSpec) -> int:
    """A transition's bytes before any chunk was built: a vector's two
    observations and scalars; an image's one new frame, keys and scalars."""
    if spec.is_image:
        return spec.frame_nbytes + 8 * spec.stack + 32
    return 2 * spec.frame_nbytes + 32


class Collector(WeightsConsumer):
    """compression: how image frames travel and are stored (replay.compression);
    the collector compresses each frame once, as it builds a chunk."""

    def __init__(
        self, env: EnvConfig, config: ActorsConfig, spec: NetSpec, index: int, seed: int, compression: str = "none"
    ):
        self.config, self.spec, self.index = config, spec, index
        self.num_envs = config.envs_per_collector
        self._env_config, self._seed, self.compression = env, seed, compression
        self._in_env_since = 0.0  # when the step() or reset() now running began (0: none)
        self._env = make_vec(env, self.num_envs)
        self.obs_spec = obs_spec_for(env, self._env.single_observation_space)
        self._view = observation_view(self.obs_spec, self.num_envs, source=index)
        self._rng = np.random.default_rng(seed)
        self._explore = BlockExplorer(self.num_envs, spec.num_actions, self._rng)
        actors = config.num_collectors * self.num_envs
        self._apex_epsilons = np.array(
            [
                apex_epsilon(index * self.num_envs + k, actors, config.apex_epsilon, config.apex_alpha)
                for k in range(self.num_envs)
            ]
        )
        self._env_restarts = 0  # env failures since the last complete chunk
        self.env_failures = 0  # in this process's life
        self._reset_env(seed)
        self._just_reset = np.zeros(self.num_envs, dtype=bool)  # next step is an autoreset step
        self._resetting = 0  # how many of them
        # Transitions per chunk: at most chunk_size, and at most chunk_bytes
        # (an image chunk holds fewer), re-estimated from each chunk built.
        self._bytes_per_transition = float(_estimated_bytes(self.obs_spec))
        self._assembler = NStepAssembler(
            self.num_envs,
            self._view.ref_shape,
            config.n_step,
            config.gamma,
            buffer_steps=self.chunk_target() // self.num_envs + config.n_step,
            obs_dtype=self._view.ref_dtype,
        )
        self._rows = np.arange(self.num_envs)
        self._net: QFunction | None = None
        self._q: np.ndarray | None = None  # Q of the current observations
        self._greedy: np.ndarray | None = None  # and its argmax
        # Newest weights, applied every WEIGHTS_CHECK_STEPS steps or WEIGHTS_CHECK_S; a noisy network acts with noise of its own stream.
        self._inbox = WeightsInbox(spec, noise=np.random.default_rng([seed, NOISE_STREAM]))
        self._stop = threading.Event()
        self._out: list[dict[str, np.ndarray]] = []
        self._out_len = 0
        self.env_steps = 0
        self.episodes = 0
        self.weight_updates = 0
        self.refused_weights = 0  # versions whose Q was not finite on the current observations
        self._sink: BatchSink | None = None  # run()'s, for stats()
        self._ep_return = np.zeros(self.num_envs)
        self._recent_returns: deque[float] = deque(maxlen=100)
        self.timers = Timers()

    # -- weights (set_weights, rewind_weights, version: WeightsConsumer's) ---

    def _apply_pending_weights(self) -> None:
        net = self._inbox.take()
        if net is None:
            return
        with np.errstate(over="ignore", invalid="ignore"):
            q = net(self._view.net_input())
        if not np.all(np.isfinite(q)):  # finite weights can still overflow: keep acting with the last good ones
            self.refused_weights += 1
            return
        self._net = net
        self.weight_updates += 1
        self._q = q
        self._greedy = self._q.argmax(axis=1)

    # -- exploration -------------------------------------------------------

    @property
    def epsilon(self) -> np.ndarray:
        """Each env copy's epsilon. Ape-X: every copy of every collector is one
        of its N actors (copy k of collector i is actor i * envs + k), so one
        collector of 16 copies explores like 16 Ape-X actors."""
        c = self.config
        if c.epsilon_schedule == "apex":
            return self._apex_epsilons
        return np.full(self.num_envs, linear_decay(self.env_steps, c.linear_start, c.linear_end, c.linear_decay_steps))

    # -- collection --------------------------------------------------------

    def _step(self) -> None:
        # The hot loop: per-step work is kept to array writes (timers are per
        # chunk); each argmax is computed once, for the priority and the next action.
        # collect() made sure of weights; the first ones set all three.
        assert self._net is not None and self._q is not None and self._greedy is not None
        q = self._q
        action = self._explore(self._greedy, self.epsilon)
        self._in_env_since = time.monotonic()  # stats() tells a hung env from a waiting collector
        try:
            raw, reward, terminated, truncated, _ = self._env.step(action)
        except Exception as e:  # noqa: BLE001 - the env's code, not ours: rebuilt by run()
            raise _EnvRaised("step") from e
        finally:
            self._in_env_since = 0.0
        obs_refs = self._view.refs()
        # A copy whose last step ended its episode has just been reset: its
        # observation (a stack) starts again.
        self._view.step(raw, self._just_reset)
        next_refs = self._view.refs()
        next_q = self._net(self._view.net_input())
        next_greedy = next_q.argmax(axis=1)
        active = ~self._just_reset
        # `done` is masked with `active`: the autoreset step's reward and flags
        # are not guaranteed (a JAX vector env keeps its reward).
        done = self._assembler.add(
            obs_refs,
            action,
            np.sign(reward) if self.config.clip_rewards else reward,
            terminated,
            truncated,
            next_refs,
            q[self._rows, action],
            next_q[self._rows, next_greedy],
            self._inbox.version,
            active,
        )
        np.add(self._ep_return, reward, out=self._ep_return, where=active)
        self.env_steps += self.num_envs - self._resetting
        self._resetting = int(np.count_nonzero(done))
        if self._resetting:
            self._recent_returns.extend(self._ep_return[done].tolist())
            self.episodes += self._resetting
            self._ep_return[done] = 0.0
        self._just_reset = done
        self._q, self._greedy = next_q, next_greedy

    def chunk_target(self) -> int:
        """Transitions in the next chunk: chunk_size, or fewer to stay within chunk_bytes."""
        c = self.config
        return int(max(16, min(c.chunk_size, c.chunk_bytes // max(1.0, self._bytes_per_transition))))

    def collect(self) -> TransitionBatch | FrameChunk:
        """Step until one chunk of transitions is ready; return it (a
        TransitionBatch, or for an image env a FrameChunk)."""
        self._apply_pending_weights()
        if self._net is None:
            raise RuntimeError(f"collector {self.index}: no weights yet (call set_weights first)")
        size = self.chunk_target()
        with self.timers.time("collect"):
            while self._out_len < size:
                # About one transition per copy per step (more at an episode's end).
                todo = max(1, -(-(size - self._out_len) // self.num_envs))
                checked = time.monotonic()
                for k in range(todo):
                    if k and (k % WEIGHTS_CHECK_STEPS == 0 or time.monotonic() - checked >= WEIGHTS_CHECK_S):
                        self._apply_pending_weights()
                        checked = time.monotonic()
                    self._step()
                emitted = self._assembler.drain()
                if emitted is not None:
                    self._out.append(emitted)
                    self._out_len += len(emitted["action"])
                self._frames_in_use()
            merged = {name: np.concatenate([o[name] for o in self._out]) for name in COLUMNS}
            chunk = self._view.chunk({name: col[:size] for name, col in merged.items()}, self.compression)
            rest = {name: col[size:] for name, col in merged.items()}
            self._out = [rest] if len(rest["action"]) else []
            self._out_len = len(rest["action"])
            self._frames_in_use()
        if isinstance(chunk, FrameChunk):  # an image env's
            self._bytes_per_transition = 0.5 * self._bytes_per_transition + 0.5 * chunk.nbytes / len(chunk)
        return chunk

    def _frames_in_use(self) -> None:
        """What the frame ring must keep: every recorded step's and every pending transition's frames."""
        self._view.in_use(
            *self._assembler.buffered_refs(), *(o[name] for o in self._out for name in ("obs", "next_obs"))
        )

    def _reset_env(self, seed: int | None) -> None:
        self._in_env_since = time.monotonic()
        try:
            raw, _ = self._env.reset(seed=None if seed is None else env_seed(seed))
        except Exception as e:  # noqa: BLE001
            raise _EnvRaised("reset") from e
        finally:
            self._in_env_since = 0.0
        self._view.reset(raw)

    def _restart_env(self, error: _EnvRaised) -> None:
        """After the env raised: print its traceback and rebuild it (new
        episodes; the windows still open are dropped), or, past
        MAX_ENV_RESTARTS failures in a row, raise EnvFailure."""
        while True:
            cause = error.__cause__
            self._env_restarts += 1
            self.env_failures += 1
            where = f"env {self._env_config.id!r} raised {type(cause).__name__}: {cause} in {error.args[0]}()"
            if self._env_restarts > MAX_ENV_RESTARTS:
                raise EnvFailure(f"{where}, {MAX_ENV_RESTARTS + 1} times in a row (collector {self.index})") from None
            print(
                f"qfleet collector {self.index}: {where}; rebuilding it ({self._env_restarts}/{MAX_ENV_RESTARTS})",
                flush=True,
            )
            traceback.print_exception(cause)
            try:
                self._env.close()
            except Exception:  # noqa: BLE001 - a broken env may not close either
                pass
            self._env = make_vec(self._env_config, self.num_envs)
            try:
                self._reset_env(self._seed + self.env_failures)
                break
            except _EnvRaised as again:
                error = again
        self._assembler.clear()
        self._ep_return[:] = 0.0
        self._just_reset[:] = False
        self._resetting = 0
        if self._net is not None:
            self._q = self._net(self._view.net_input())
            self._greedy = self._q.argmax(axis=1)

    def run(self, sink: BatchSink, progress: dict | None = None, max_chunks: int | None = None) -> dict:
        """collect() and sink.insert() until stop() (or max_chunks); returns stats().

        progress: an earlier process's `progress()`, restored here, before the
        first step (as an argument, so it cannot race the loop on another thread)."""
        if progress is not None:
            self.restore_progress(progress)
        self._sink = sink
        if not self._wait_for_weights():
            self._stop.clear()
            return self.stats()  # stopped before any weights came
        chunks = 0
        while not self._stop.is_set() and (max_chunks is None or chunks < max_chunks):
            try:
                batch = self.collect()
            except _EnvRaised as e:
                self._restart_env(e)
                continue
            self._env_restarts = 0
            with self.timers.time("insert"):
                while not sink.insert(batch) and not self._stop.is_set():
                    self._stop.wait(REFUSED_INSERT_WAIT_S)  # the replay is ahead of the learner
            chunks += 1
        self._stop.clear()  # consumed: a later run() (a benchmark's next slice) runs again
        return self.stats()

    def _wait_for_weights(self) -> bool:
        """Wait for the first weights (the driver sends the newest version to a
        new process); False if stop() came first."""
        deadline = time.monotonic() + FIRST_WEIGHTS_TIMEOUT_S
        while not self._inbox.arrived.wait(0.05):
            if self._stop.is_set():
                return False
            if time.monotonic() > deadline:
                raise RuntimeError(f"collector {self.index}: no weights within {FIRST_WEIGHTS_TIMEOUT_S:.0f}s")
        return True

    def stop(self) -> None:
        """Ends run(), or the next one if none is running: a stop() is never lost."""
        self._stop.set()

    def progress(self) -> dict:
        """What a checkpoint keeps: counters (the linear schedule's position) and
        the exploration RNG. Env state is not kept: a resumed run starts new episodes."""
        with self._rng.bit_generator.lock:  # the loop thread may be drawing from it
            rng = json.dumps(self._rng.bit_generator.state)
        return {"env_steps": self.env_steps, "episodes": self.episodes, "rng": rng}

    def restore_progress(self, progress: dict) -> None:
        """Continue from `progress()` of an earlier run."""
        self.env_steps, self.episodes = int(progress["env_steps"]), int(progress["episodes"])
        if progress.get("rng"):
            self._rng.bit_generator.state = json.loads(progress["rng"])
            self._explore.redraw()

    def stats(self) -> dict:
        returns = list(self._recent_returns)
        return {
            "index": self.index,
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "epsilon": float(self.epsilon.mean()),
            "policy_version": self.version,
            "weight_updates": self.weight_updates,
            "refused_weights": self.refused_weights,
            "env_failures": self.env_failures,
            "mean_return": float(np.mean(returns)) if returns else None,
            # Seconds the env has been inside one step() or reset() (0: not in one): a hung env shows here.
            "env_busy_s": time.monotonic() - since if (since := self._in_env_since) else 0.0,
            "time": time.time(),
            "pid": os.getpid(),
            # Transitions each shard took from this process (a ShardedSink's count): where the data went.
            "stored_per_shard": list(getattr(self._sink, "stored_per_shard", None) or []) or None,
            **self.timers.means_ms(),
        }
