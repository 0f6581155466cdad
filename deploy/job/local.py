"""--local mode: every component in this one process, without Ray, as a
`Job` that deploy/job/run.py drives. More: docs/modules.md."""

from __future__ import annotations

import os
from pathlib import Path

from actors.collector import Collector
from actors.evaluator import Evaluator
from common import wire
from common.batch import FrameChunk, TransitionBatch
from common.config import Config
from deploy.job import run
from deploy.job.components import Assembly
from deploy.job.monitor import Counters
from deploy.job.process.signals import StopRequest, graceful_stop
from deploy.rundir.checkpoint import RunState
from deploy.rundir.layout import snapshot_name
from deploy.rundir.run_dir import RunDir
from learner.learner import Learner
from replay.client import LocalReplay
from replay.shard import ReplayError, ReplayShard

# Updates the learner may take in one turn of the loop before collectors go again.
MAX_UPDATES_PER_TURN = 64


class LocalPublisher:
    """Encodes each weights version once and hands it to every consumer."""

    def __init__(self, consumers: list):
        self.consumers = consumers
        self._latest: bytes | None = None

    def publish(self, version: int, weights: dict) -> None:
        self._latest = wire.encode_weights(version, weights)
        for consumer in self.consumers:
            consumer.set_weights(self._latest)

    def latest(self) -> list:
        return [self._latest] if self._latest is not None else []


# Where every component of a --local run is: this process, on this machine, with no Ray node.
HERE = {"node_id": None, "node_ip": "127.0.0.1"}


class LocalJob:
    """The components of a --local run, and the replay's in-process shards:
    a turn is one chunk from each collector, up to MAX_UPDATES_PER_TURN
    updates, and an evaluation every run.local_eval_every updates."""

    def __init__(
        self,
        config: Config,
        run_id: str | None = None,
        run_dir: Path | None = None,
        resume: tuple[bytes, RunState] | None = None,
    ):
        parts = Assembly.of(config, run_id)
        self.config, self.run_id, self.run_dir, self.resume = config, run_id, run_dir, resume
        self.shards = [ReplayShard(**parts.shard(j)) for j in range(config.replay.num_shards)]
        self.replay = LocalReplay(self.shards, **parts.sampler())
        self.collectors = [Collector(**parts.collector(i)) for i in range(config.actors.num_collectors)]
        self.evaluator = Evaluator(config.env, parts.spec, **parts.evaluation())
        self.learner = Learner(**parts.learner(self.replay, LocalPublisher([*self.collectors, self.evaluator])))
        self.restored: list[dict] = [{"restored_items": 0, "restore_error": None} for _ in self.shards]
        self._pending: list[TransitionBatch | FrameChunk | None] = [None] * len(self.collectors)
        self._evals: list[dict] = []  # finished since the last poll
        self._last_eval_at = 0

    def restore(self, run_dir: Path, resume: tuple[bytes, RunState]) -> None:
        learner_state, run_state = resume
        self.learner.load_state(learner_state)
        for collector, progress in zip(self.collectors, run_state.collectors):
            collector.restore_progress(progress)
        for j, shard in enumerate(self.shards):
            path = Path(run_dir) / snapshot_name(j)
            if path.exists():
                try:
                    shard.restore(path)
                    self.restored[j]["restored_items"] = shard.size
                except ReplayError as e:
                    self.restored[j]["restore_error"] = str(e)
                    print(f"qfleet: replay shard {j} starts empty: {e}", flush=True)

    def start(self) -> None:
        if self.resume is not None:
            assert self.run_dir is not None, "a resumed LocalJob is given its run directory"
            self.restore(self.run_dir, self.resume)
        self._last_eval_at = self.learner.updates
        self.learner.publish()  # the current version reaches every collector before the first step

    def turn(self) -> None:
        for i, collector in enumerate(self.collectors):
            chunk = self._pending[i]
            if chunk is None:
                chunk = self._pending[i] = collector.collect()
            if self.replay.insert(chunk):
                self._pending[i] = None
        for _ in range(MAX_UPDATES_PER_TURN):
            if self.learner.step() is None:
                break
        if self.learner.updates - self._last_eval_at >= self.config.run.local_eval_every:
            self._last_eval_at = self.learner.updates
            self._evals.append(self.evaluator.evaluate())

    def poll(self) -> tuple[Counters, list[dict]]:
        evals, self._evals = self._evals, []
        counters = Counters.of(
            [c.stats() for c in self.collectors],
            [s.stats() for s in self.shards],
            self.learner.stats(),
            {"actors/restarts": 0, "replay/restarts": 0},  # nothing here restarts: a failure ends the run
        )
        return counters, evals

    def save(self, snapshots: bool) -> tuple[bytes, list[dict]]:
        if snapshots:
            assert self.run_dir is not None, "a LocalJob that saves is given its run directory"
            for j, shard in enumerate(self.shards):
                shard.save(Path(self.run_dir) / snapshot_name(j))
        return self.learner.state(), [c.progress() for c in self.collectors]

    def stop(self, hurry: bool) -> None:
        pass  # no loop runs between turns

    def kill(self) -> None:
        pass  # nothing outlives this process

    def report(self) -> dict:
        """The same account as a Ray job's, with what is true of one process."""
        everywhere = list(range(len(self.shards)))
        return run.report(
            [run.collector_entry(c.stats(), everywhere, 0, HERE) for c in self.collectors],
            [run.shard_entry(j, {**s.stats(), **self.restored[j]}, 0, HERE) for j, s in enumerate(self.shards)],
            {"host": "driver", **HERE},
            {
                "mode": "local",
                "reason": "--local: every component in this one process",
                "nodes": [{**HERE, "resources": {"CPU": float(os.cpu_count() or 1)}}],
            },
            moved=[],
            snapshot_errors=[],  # a snapshot that cannot be written fails the checkpoint here
            stalls=[],
        )


def build_local(config: Config):
    """(collectors, replay, learner, evaluator) of a --local run."""
    job = LocalJob(config)
    return job.collectors, job.replay, job.learner, job.evaluator


def run_local(
    config: Config,
    run_dir: RunDir | Path,
    start_time: float,
    resume: tuple[bytes, RunState] | None = None,
    stop: StopRequest | None = None,
) -> dict:
    """Run (or, with `resume`, continue) a job in this process; returns summary.json's content."""
    session = run.Session.of(config, run_dir, resume)
    monitor = run.open_monitor(session, start_time)
    monitor.extra["learner_host"] = "driver"
    with graceful_stop(stop) as stop:
        return run.run(
            session,
            monitor,
            lambda: LocalJob(config, session.run_id, session.run_dir.path, resume),
            stop,
        )
