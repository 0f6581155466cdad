"""The one life of a job, whichever runner hosts it (Ray's Topology, or
--local's LocalJob, both a `Job`): run identity, the monitor, where a resumed
run took up; then "should stop? -> a turn of work -> tick -> checkpoint when
due" until a stop condition; the final checkpoint; fail or finish. The
checkpoint writer and summary.json's account of the components are here
once, so the two runners cannot drift apart. No Ray here (pyproject.toml's
import contracts hold it): --local never imports it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from common import wire
from common.config import Config
from common.errors import RefusedInput
from deploy.job.errors import JobError
from deploy.job.monitor import Counters, Every, RunMonitor, replay_bytes_per_transition, run_identity
from deploy.job.process.signals import StopRequest
from deploy.rundir import checkpoint
from deploy.rundir.checkpoint import RunState
from deploy.rundir.layout import RunDirError
from deploy.rundir.run_dir import RunDir

# What summary.json keeps of a collector's stats, beside where it ran and how often it restarted.
COLLECTOR_KEYS = ("index", "env_steps", "policy_version", "weight_updates", "epsilon", "env_failures")


class Job(Protocol):
    """A job's components, however hosted; run() drives them."""

    def start(self) -> None:
        """Restore a resumed run's state, publish the first weights, start any loops."""

    def turn(self) -> None:
        """One turn of work (--local: collect, learn, evaluate when due; Ray: wait a tick and look after the actors)."""

    def poll(self) -> tuple[Counters, list[dict]]:
        """The counters now, and the evaluations finished since the last poll."""

    def save(self, snapshots: bool) -> tuple[bytes, list[dict]]:
        """What a checkpoint holds: the learner's state and each collector's progress; the replay's snapshots
        written too unless `snapshots` is False. An OSError is the run directory's (run() words it)."""

    def stop(self, hurry: bool) -> None:
        """Ask every loop to end, and wait for them (briefly when hurried)."""

    def report(self) -> dict:
        """summary.json's account of the components (report() below gives its shape)."""

    def kill(self) -> None:
        """End everything now (after a failure, and after the end: named actors outlive a job)."""


@dataclass(frozen=True)
class Session:
    """This session of a run: its config, directory, id, and what it continues."""

    config: Config
    run_dir: RunDir
    run_id: str
    earlier_s: float  # seconds the run's earlier sessions spent
    resume: tuple[bytes, RunState] | None

    @classmethod
    def of(cls, config: Config, run_dir: RunDir | Path, resume: tuple[bytes, RunState] | None = None) -> Session:
        run_id, earlier_s = run_identity(resume[1] if resume is not None else None)
        return cls(config, RunDir.of(run_dir), run_id, earlier_s, resume)


def open_monitor(session: Session, start_time: float, on_eval: Callable[[dict], None] | None = None) -> RunMonitor:
    """The run's monitor, knowing where a resumed run took up."""
    monitor = RunMonitor(session.config, session.run_dir, start_time, earlier_s=session.earlier_s)
    monitor.on_eval_listener = on_eval
    if session.resume is not None:
        monitor.resumed_from(session.resume[1])
    monitor.extra["run_id"] = session.run_id
    return monitor


def run(session: Session, monitor: RunMonitor, make_job: Callable[[], Job], stop: StopRequest) -> dict:
    """Make the job and live its life; summary.json's content. A failure
    (JobError, or a RefusedInput such as RunDirError) is recorded as failed,
    with what the components said, and raised again."""
    job: Job | None = None
    try:
        job = make_job()
        _live(session, monitor, job, stop)
    except (JobError, RefusedInput) as e:
        if job is not None:
            job.kill()
            monitor.extra.update(job.report())
        monitor.fail(str(e))
        raise
    finally:
        if job is not None:
            job.kill()
    monitor.extra.update(job.report())
    return monitor.finish()


def _live(session: Session, monitor: RunMonitor, job: Job, stop: StopRequest) -> None:
    """Start, turn until a stop condition, stop, then the final checkpoint (skipped when the stop is hurried)."""
    checkpoints = Every(session.config.run.checkpoint_period_s)
    job.start()
    while monitor.should_stop(stop.is_set()) is None:
        job.turn()
        monitor.tick(_observe(job, monitor))
        if checkpoints.due():
            write_checkpoint(session, monitor, job)
            checkpoints.done()
    job.stop(hurry=stop.hurry.is_set())
    # The counters at the stop, not the last tick's: summary.json and the final checkpoint then agree.
    _observe(job, monitor)
    if not stop.hurry.is_set():  # the final one; no replay snapshots into a store that is lost to this run
        write_checkpoint(session, monitor, job, snapshots=stop.store_writable)


def _observe(job: Job, monitor: RunMonitor) -> Counters:
    """The job's counters and evaluations since the last poll, handed to the monitor; the counters."""
    counters, evals = job.poll()
    monitor.counters = counters
    for result in evals:
        monitor.on_eval(result)
    return counters


def write_checkpoint(session: Session, monitor: RunMonitor, job: Job, snapshots: bool = True) -> None:
    """The learner's state and the run's counters, written atomically (deploy/rundir/checkpoint.py)."""
    out_dir = session.run_dir.path
    try:
        learner_state, progress = job.save(snapshots)
        updates = wire.require(wire.decode(learner_state, checkpoint.LEARNER_KIND), "updates", int, "learner")
        state = RunState(
            updates,
            progress,
            session.earlier_s + monitor.elapsed(),
            monitor.best_eval,
            session.run_id,
            monitor.history(),
        )
        checkpoint.write(out_dir, learner_state, state)
    except OSError as e:
        raise RunDirError(
            f"{out_dir}: cannot write the checkpoint ({e.strerror or e}); the previous one is intact"
        ) from None


# summary.json's account of the components: one shape, whichever runner.


def collector_entry(stats: dict, home_shards: list[int], restarts: int, where: dict) -> dict:
    """A collector's entry: its counters, the shards it inserts into, its restarts, where it ran."""
    return {
        **{k: stats.get(k) for k in COLLECTOR_KEYS},
        "home_shards": home_shards,
        "stored_per_shard": stats.get("stored_per_shard"),
        "restarts": restarts,
        **where,
    }


def shard_entry(j: int, stats: dict, restarts: int, where: dict) -> dict:
    """A replay shard's entry: what it holds and took, its restarts and restore, where it ran."""
    return {
        "index": j,
        "size": stats["size"],
        "bytes": stats.get("bytes", 0),
        "inserted": stats.get("inserted", 0),
        "restarts": restarts,
        "restored_items": stats.get("restored_items", 0),
        "restore_error": stats.get("restore_error"),
        **where,
    }


def report(
    collectors: list[dict],
    shards: list[dict],
    learner: dict,
    placement: dict,
    moved: list[dict],
    snapshot_errors: list[str],
    stalls: list,
) -> dict:
    """What summary.json says about the components (entries from collector_entry and shard_entry)."""
    return {
        "collectors": collectors,
        "shards": shards,
        "learner": learner,
        # What the replay holds in memory per transition (images: frames once, lz4 if configured).
        "replay_bytes_per_transition": replay_bytes_per_transition(shards),
        "placement": placement,
        "moved": moved,
        "snapshot_errors": snapshot_errors,
        "stalls": stalls,
    }
