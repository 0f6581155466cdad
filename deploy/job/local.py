"""--local mode: every component in this one process, without Ray. More: docs/modules.md."""

from __future__ import annotations

from pathlib import Path

from actors.collector import Collector
from actors.evaluator import Evaluator
from common import wire
from common.batch import FrameChunk, TransitionBatch
from common.config import Config
from deploy.job.components import Assembly
from deploy.job.monitor import Counters, Every, RunMonitor, replay_bytes_per_transition, run_identity
from deploy.job.signals import StopRequest, graceful_stop
from deploy.rundir import checkpoint
from deploy.rundir.checkpoint import RunState
from deploy.rundir.layout import RunDirError, snapshot_name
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


class LocalJob:
    """The components of a --local run, and the replay's in-process shards."""

    def __init__(self, config: Config, run_id: str | None = None):
        parts = Assembly.of(config, run_id)
        self.config, self.run_id = config, run_id
        self.shards = [ReplayShard(**parts.shard(j)) for j in range(config.replay.num_shards)]
        self.replay = LocalReplay(self.shards, **parts.sampler())
        self.collectors = [Collector(**parts.collector(i)) for i in range(config.actors.num_collectors)]
        self.evaluator = Evaluator(config.env, parts.spec, **parts.evaluation())
        self.learner = Learner(**parts.learner(self.replay, LocalPublisher([*self.collectors, self.evaluator])))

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
                except ReplayError as e:
                    print(f"qfleet: replay shard {j} starts empty: {e}", flush=True)

    def checkpoint(
        self, run_dir: Path, elapsed_s: float, best_eval_return: float | None, history: dict | None = None
    ) -> None:
        try:
            for j, shard in enumerate(self.shards):
                shard.save(Path(run_dir) / snapshot_name(j))
            state = RunState(
                self.learner.updates,
                [c.progress() for c in self.collectors],
                elapsed_s,
                best_eval_return,
                self.run_id,
                history,
            )
            checkpoint.write(run_dir, self.learner.state(), state)
        except OSError as e:
            raise RunDirError(
                f"{run_dir}: cannot write the checkpoint ({e.strerror or e}); the previous one is intact"
            ) from None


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
    run_dir = RunDir.of(run_dir)
    out_dir = run_dir.path
    run_id, earlier_s = run_identity(resume[1] if resume is not None else None)
    job = LocalJob(config, run_id)
    if resume is not None:
        job.restore(out_dir, resume)
    monitor = RunMonitor(config, run_dir, start_time, earlier_s=earlier_s)
    monitor.extra["run_id"] = run_id
    if resume is not None:
        monitor.resumed_from(resume[1])
    job.learner.publish()  # the current version reaches every collector before the first step
    with graceful_stop(stop) as interrupted:
        try:
            _loop(config, job, monitor, interrupted, out_dir, earlier_s)
            if not interrupted.hurry.is_set():
                job.checkpoint(out_dir, earlier_s + monitor.elapsed(), monitor.best_eval, monitor.history())
        except RunDirError as e:
            monitor.fail(str(e))
            raise
    shards = [s.stats() for s in job.shards]
    monitor.extra["shards"] = [
        {"index": j, "size": s["size"], "bytes": s["bytes"], "inserted": s["inserted"]} for j, s in enumerate(shards)
    ]
    monitor.extra["replay_bytes_per_transition"] = replay_bytes_per_transition(shards)
    return monitor.finish()


def _loop(
    config: Config, job: LocalJob, monitor: RunMonitor, interrupted: StopRequest, out_dir: Path, earlier_s: float
) -> None:
    collectors, learner = job.collectors, job.learner
    pending: list[TransitionBatch | FrameChunk | None] = [None] * len(collectors)
    last_eval_at = learner.updates
    checkpoints = Every(config.run.checkpoint_period_s)
    while monitor.should_stop(interrupted.is_set()) is None:
        for i, collector in enumerate(collectors):
            chunk = pending[i]
            if chunk is None:
                chunk = pending[i] = collector.collect()
            if job.replay.insert(chunk):
                pending[i] = None
        for _ in range(MAX_UPDATES_PER_TURN):
            if learner.step() is None:
                break
        if learner.updates - last_eval_at >= config.run.local_eval_every:
            last_eval_at = learner.updates
            monitor.on_eval(job.evaluator.evaluate())
        monitor.tick(
            Counters(
                env_steps=sum(c.env_steps for c in collectors),
                updates=learner.updates,
                replay_size=job.replay.size(),
                policy_lag=learner.updates - min(c.version for c in collectors),
            )
        )
        if checkpoints.due():
            job.checkpoint(out_dir, earlier_s + monitor.elapsed(), monitor.best_eval, monitor.history())
            checkpoints.done()
