"""Where the job's one Learner runs: a thread of the driver, or a Ray actor. More: docs/modules.md."""

from __future__ import annotations

import os
import sys
import threading
from typing import Any

import ray
from ray.exceptions import RayActorError, RayTaskError

from common import wire
from deploy.job.errors import JobError, ResourceError
from deploy.job.process.threads import WatchedThread
from deploy.job.ray.locations import located
from deploy.job.ray.ray_clients import RayWeightsPublisher
from deploy.rundir.checkpoint import LEARNER_KIND
from replay.client import ShardedSource

JOIN_TIMEOUT_S = 5.0
_warm_up: threading.Thread | None = None


def warm_up() -> None:
    """Start importing the learner (torch) in a thread, to overlap ray.init."""
    global _warm_up
    if _warm_up is None:
        _warm_up = threading.Thread(target=_import_learner, name="qfleet-import-torch", daemon=True)
        _warm_up.start()


# The import thread's niceness (Linux: per thread). Ray's start-up is a chain
# of processes, each waiting for the one before; an import at normal priority
# took CPU from that chain. At 19 the first update came at a median 4.8 s
# from the command's start against 5.1 s (12 starts each, interleaved), and
# the slowest start at 5.4 s against 6.8 s.
IMPORT_NICENESS = 19


def _import_learner() -> None:
    if sys.platform == "linux":  # elsewhere the nice value is per process, and a thread id is not a pid
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), IMPORT_NICENESS)
        except OSError:  # not allowed here: import at the normal priority
            pass
    try:
        import learner.learner  # noqa: F401
    except Exception:  # noqa: BLE001 - the real import in DriverLearner raises it again, on the right thread
        pass


class _Hosted:
    """What a host asks of the Learner it holds, in its own process: the same
    calls for a thread of the driver and for a learner actor."""

    _learner: Any
    _publisher: RayWeightsPublisher  # the learner's own, with latest() (its WeightsPublisher has none)

    def restore(self, payload: bytes) -> int:
        """Load a checkpoint's state; the updates it holds."""
        self._learner.load_state(payload)
        return self._learner.updates

    def publish(self) -> None:
        self._learner.publish()

    def latest_weights(self) -> list:
        """[the newest published weights' ref], for a collector that (re)starts."""
        return self._publisher.latest()

    def stats(self) -> dict:
        return self._learner.stats()

    def save(self) -> bytes:
        return self._learner.state()


class DriverLearner(_Hosted):
    def __init__(self, config, spec, source: ShardedSource, publisher: RayWeightsPublisher, seed: int):
        from learner.learner import Learner, NoCudaError  # waits for warm_up()'s import, if one is running

        try:
            self._learner = Learner(config, spec, source, publisher, seed)
        except NoCudaError as e:
            raise ResourceError(str(e)) from None
        self._publisher = publisher
        self._stopping = False
        self._thread = WatchedThread(self._learner.run, name="qfleet-learner")

    def start(self) -> None:
        self._thread.start()

    def check(self) -> None:
        alive = self._thread.is_alive()  # before the error: a thread that fails in between is still seen failing
        error = self._thread.error
        if error is not None:
            raise JobError(f"the learner failed: {error!r}") from error
        if not alive and not self._stopping:
            raise JobError("the learner loop ended before it was told to stop")

    def stop(self, timeout_s: float) -> None:
        self._stopping = True
        self._learner.stop()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def kill(self) -> None:
        self.stop(JOIN_TIMEOUT_S)


class LearnerActor(_Hosted):
    """The Learner as a Ray actor. torch is imported in the actor's process
    only: a driver that is a Ray Client never loads it."""

    def __init__(self, config, spec, source: ShardedSource, publisher: RayWeightsPublisher, seed: int):
        from learner.learner import Learner

        self._learner = Learner(config, spec, source, publisher, seed)
        self._publisher = publisher

    def run(self) -> dict:
        return self._learner.run()

    def stop(self) -> None:
        self._learner.stop()


# A learner actor that dies this many times in a row without an update in
# between is not brought back again: the job stops with one line.
MAX_FUTILE_LEARNER_RESTARTS = 3
# And one that dies this many times in all (each time after some updates,
# before its next checkpoint) is not brought back either.
MAX_LEARNER_RESTARTS = 20
LEARNER_CALL_TIMEOUT_S = 60.0  # a restore or publish on a new process (torch's import included)


class ActorLearner:
    """options: the actor's Ray options, from deploy/job/ray/placement.py: its CPUs,
    its GPUs (learner.num_gpus, at least 1 for device "cuda"; "auto" uses
    one only if it reserved one: Ray hides the GPUs it did not reserve),
    custom resources and scheduling strategy. The plan has already checked
    that some node can hold it: else it would wait for ever.

    Restarted in place: when the actor's process dies (its node lost, a
    SIGKILL, the OOM killer), the next call that finds it dead makes a new
    one with the same arguments, restores it from the last checkpoint this
    host saved or restored (weights, target, optimiser, counters; a fresh
    learner if there was none yet), calls `before_publish` (the collectors
    forget their weights version: the restored one is lower) and publishes,
    then starts its loop. The updates since that checkpoint are lost, and
    counted: run.checkpoint_period_s is the knob. Ray's own max_restarts
    would rerun the constructor only, without the state.
    """

    def __init__(
        self,
        config,
        spec,
        source: ShardedSource,
        publisher: RayWeightsPublisher,
        seed: int,
        options: dict,
        before_publish=lambda: None,
    ):
        self._args = (config, spec, source, publisher, seed)
        self._options = options
        self._before_publish = before_publish
        self._checkpoint: bytes | None = None  # the last state saved or restored: what a new process starts from
        self._checkpoint_updates = 0
        self._last_updates = 0  # the last count the learner reported
        self._updates_at_restart = -1
        self._futile_restarts = 0
        self.restarts = 0
        self.updates_lost: list[int] = []  # per restart: the updates since the checkpoint it restored
        self._loop = None
        self.handle = self._create()

    def _create(self):
        # A new name per process: the dead one's may not be free yet.
        name = "qfleet-learner" if self.restarts == 0 else f"qfleet-learner-{self.restarts}"
        return (
            ray.remote(located(LearnerActor)).options(max_concurrency=2, name=name, **self._options).remote(*self._args)
        )

    def _revive(self, error: Exception) -> None:
        """The process died: a new one from the last checkpoint, published and running."""
        while True:
            if self._last_updates == self._updates_at_restart:
                self._futile_restarts += 1
            else:
                self._futile_restarts = 0
            last = str(error).strip().splitlines()[-1][:200] if str(error).strip() else type(error).__name__
            if self.restarts >= MAX_LEARNER_RESTARTS:
                raise JobError(f"the learner keeps dying: {self.restarts} restarts in all (last: {last})")
            if self._futile_restarts >= MAX_FUTILE_LEARNER_RESTARTS:
                raise JobError(
                    f"the learner keeps dying: {self._futile_restarts} restarts in a row without an update "
                    f"(last: {last})"
                )
            self.restarts += 1
            self.updates_lost.append(max(0, self._last_updates - self._checkpoint_updates))
            try:
                ray.kill(self.handle, no_restart=True)
            except Exception:  # noqa: BLE001 - already gone
                pass
            self.handle = self._create()
            self._last_updates = self._updates_at_restart = self._checkpoint_updates
            step = "restore its checkpoint"
            try:
                if self._checkpoint is not None:
                    ray.get(self.handle.restore.remote(self._checkpoint), timeout=LEARNER_CALL_TIMEOUT_S)
                self._before_publish()
                step = "publish its weights"
                ray.get(self.handle.publish.remote(), timeout=LEARNER_CALL_TIMEOUT_S)
            except (RayActorError, ray.exceptions.GetTimeoutError) as e:
                error = e  # the new one died too (or never came up): again, within the budget
                continue
            except RayTaskError as e:
                raise JobError(f"the restarted learner cannot {step}: {e.cause!r}") from None
            self._loop = self.handle.run.remote()
            return

    def restore(self, payload: bytes) -> None:
        self._checkpoint_updates = self._last_updates = ray.get(self.handle.restore.remote(payload))
        self._checkpoint = payload

    def publish(self) -> None:
        ray.get(self.handle.publish.remote())

    def latest_weights(self) -> list:
        try:
            return ray.get(self.handle.latest_weights.remote(), timeout=10)
        except (RayActorError, ray.exceptions.GetTimeoutError):
            return []  # check() finds a dead learner and brings it back

    def start(self) -> None:
        self._loop = self.handle.run.remote()

    def check(self) -> None:
        if self._loop is None or not ray.wait([self._loop], timeout=0)[0]:
            return
        try:
            ray.get(self._loop)
        except RayActorError as e:
            self._revive(e)
            return
        except RayTaskError as e:
            raise JobError(f"the learner failed: {e.cause!r}") from None
        raise JobError("the learner loop ended before it was told to stop")

    def _call(self, method: str):
        """The actor's `method`, on a new process if this one has died."""
        while True:
            try:
                return ray.get(getattr(self.handle, method).remote())
            except RayActorError as e:
                self._revive(e)

    def stats(self) -> dict:
        stats = self._call("stats")
        self._last_updates = stats["updates"]
        return stats

    def save(self) -> bytes:
        payload = self._call("save")
        self._checkpoint = payload
        self._checkpoint_updates = self._last_updates = wire.require(
            wire.decode(payload, LEARNER_KIND), "updates", int, "learner"
        )
        return payload

    def report(self) -> dict:
        """What summary.json says about its restarts."""
        return {"restarts": self.restarts, "updates_lost": self.updates_lost}

    def stop(self, timeout_s: float) -> None:
        self.handle.stop.remote()
        if self._loop is not None:
            ray.wait([self._loop], timeout=timeout_s)

    def kill(self) -> None:
        ray.kill(self.handle, no_restart=True)
