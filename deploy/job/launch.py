"""`run_ray`: a whole job on Ray, from start to summary: Ray started or
joined (ray_session.py), the components made (topology.py), version 0
published, their loops started, then every tick their counters read,
progress reported, a checkpoint written when due, and everything stopped at
the budget, a signal or a confirmed target."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

import ray

from common.config import Config
from common.errors import RefusedInput
from deploy.job.errors import JobError
from deploy.job.learner_host import warm_up
from deploy.job.monitor import RSS_PERIOD_S, Counters, Every, RunMonitor, run_identity
from deploy.job.ray_session import CONNECT_TIMEOUT_S, private_dir, ray_session, use_worker_env_here
from deploy.job.session import record_session, start_reaper
from deploy.job.signals import StopRequest, graceful_stop
from deploy.job.topology import Topology, warn_if_node_local
from deploy.rundir.checkpoint import RunState
from deploy.rundir.run_dir import RunDir

TICK_S = 0.25
ACTORS_MEMORY_NOTE = (  # on a cluster each actor reports its memory as often as the driver reads its own
    "this driver's process tree, plus each qfleet actor's own process (collectors, shards, a learner actor) on "
    f"whichever node it runs, as it reports every {RSS_PERIOD_S:g} s; Ray's own processes on the nodes are not counted"
)


def run_ray(
    config: Config,
    run_dir: RunDir | Path,
    start_time: float,
    address: str | None = None,
    resume: tuple[bytes, RunState] | None = None,
    learner_in_driver: bool | None = None,
    stop: StopRequest | None = None,
    on_eval: Callable[[dict], None] | None = None,
    connect_timeout_s: float = CONNECT_TIMEOUT_S,
) -> dict:
    """Run (or, with `resume`, continue) a job; returns summary.json's content.

    learner_in_driver (None: decide here): the learner runs in this process
    with a local Ray (started here, or one already initialised here), as an
    actor when connecting to a cluster. stop: the CLI's StopRequest, installed
    before Ray starts (else one is installed here). A failure raises JobError
    (or a RefusedInput: RunDirError, InputError) after summary.json recorded it as failed.
    run_dir: the run's directory (a RunDir: its local path and, for a run
    kept in an object store, the URI the shards write their snapshots to).
    on_eval: called with RunMonitor.progress() after each evaluation (a
    sweep's trial reports it to Ray Tune). Run inside a Ray actor (a sweep's
    trial), the job uses that actor's Ray and placement group as they are.
    connect_timeout_s: the most joining a cluster may take (ray_session)."""
    run_dir = RunDir.of(run_dir)
    out_dir = run_dir.path
    inside_actor = ray.is_initialized() and ray.get_runtime_context().get_actor_id() is not None
    local = not (address or os.environ.get("RAY_ADDRESS") or inside_actor)
    if learner_in_driver is None:
        learner_in_driver = local
    if local:
        use_worker_env_here()  # before warm_up()'s thread reads it
    if learner_in_driver:
        warm_up()  # import torch while ray.init starts Ray's processes
    Path(out_dir).mkdir(parents=True, exist_ok=True)  # the CLI claimed it; a direct caller may not have
    run_id, earlier_s = run_identity(resume[1] if resume is not None else None)
    if local:
        record_session(out_dir)  # the driver, before any Ray process exists
        start_reaper(out_dir)  # kills what a SIGKILLed driver's Ray leaves behind, from ray.init on
    with graceful_stop(stop) as stop, ray_session(address, connect_timeout_s, stop):
        stop.reinstall()  # ray.init took SIGTERM
        record_session(out_dir, private_dir())  # now with its Ray's processes and its private directory
        monitor = RunMonitor(config, run_dir, start_time, earlier_s=earlier_s)
        monitor.on_eval_listener = on_eval
        if resume is not None:
            monitor.resumed_from(resume[1])
        monitor.extra["run_id"] = run_id
        monitor.extra["learner_host"] = "driver" if learner_in_driver else "actor"
        topology = None
        try:
            topology = Topology(
                config,
                run_dir,
                run_id,
                resume,
                learner_in_driver,
                namespace=f"qfleet-{run_id}" if inside_actor else None,
            )
            warn_if_node_local(run_dir.root, topology.plan)
            if not local:  # the actors' processes are not in this one's tree: each reports its own
                topology.locations.period_s = RSS_PERIOD_S
                monitor.count_memory_of(topology.locations.memory_mb, ACTORS_MEMORY_NOTE)
            _drive(config, topology, monitor, stop, earlier_s)
        except (JobError, RefusedInput) as e:  # RefusedInput: InputError, ResourceError, RunDirError among them
            if topology is not None:
                topology.kill()
                monitor.extra.update(topology.report())
            monitor.fail(str(e))
            raise
        finally:
            if topology is not None:
                topology.kill()  # named actors outlive a job in a shared Ray (a test session, a cluster)
        monitor.extra.update(topology.report())
        return monitor.finish()


def _drive(config: Config, topology: Topology, monitor: RunMonitor, stop: StopRequest, earlier_s: float) -> None:
    """Start the loops, watch them every tick until a stop condition, then stop
    them and write the final checkpoint (skipped when the stop is hurried)."""
    checkpoints = Every(config.run.checkpoint_period_s)
    topology.start()
    while monitor.should_stop(stop.is_set()) is None:
        time.sleep(TICK_S)
        topology.check_loops()
        topology.snapshot_if_due()
        monitor.tick(_observe(topology, monitor))
        if checkpoints.due():
            topology.checkpoint(earlier_s + monitor.elapsed(), monitor.best_eval, monitor.history())
            checkpoints.done()
    topology.stop(hurry=stop.hurry.is_set())
    # The counters at the stop, not the last tick's: summary.json and the
    # final checkpoint then agree.
    _observe(topology, monitor)
    if not stop.hurry.is_set():  # the final one; no replay snapshots into a store that is lost to this run
        topology.checkpoint(
            earlier_s + monitor.elapsed(), monitor.best_eval, monitor.history(), snapshots=stop.store_writable
        )


def _observe(topology: Topology, monitor: RunMonitor) -> Counters:
    """The actors' counters and evaluations since the last poll, handed to the monitor; the counters."""
    counters, evals = topology.poll()
    monitor.counters = counters
    for result in evals:
        monitor.on_eval(result)
    return counters
