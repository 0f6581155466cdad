"""`run_ray`: a whole job on Ray, from start to summary: Ray started or
joined (ray_session.py), the components made as actors (topology.py), and
the job's life lived by deploy/job/run.py, as --local's is."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import ray

from common.config import Config
from deploy.job import run
from deploy.job.monitor import RSS_PERIOD_S, RunMonitor
from deploy.job.process.session import record_session, start_reaper
from deploy.job.process.signals import StopRequest, graceful_stop
from deploy.job.ray.learner_host import warm_up
from deploy.job.ray.ray_session import CONNECT_TIMEOUT_S, private_dir, ray_session, use_worker_env_here
from deploy.job.ray.topology import Topology, warn_if_node_local
from deploy.rundir.checkpoint import RunState
from deploy.rundir.run_dir import RunDir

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
    session = run.Session.of(config, run_dir, resume)
    inside_actor = ray.is_initialized() and ray.get_runtime_context().get_actor_id() is not None
    local = not (address or os.environ.get("RAY_ADDRESS") or inside_actor)
    if learner_in_driver is None:
        learner_in_driver = local
    _prepare_driver(session.run_dir.path, local, learner_in_driver)
    with graceful_stop(stop) as stop, ray_session(address, connect_timeout_s, stop):
        stop.reinstall()  # ray.init took SIGTERM
        record_session(session.run_dir.path, private_dir())  # now with its Ray's processes and its private directory
        monitor = run.open_monitor(session, start_time, on_eval)
        monitor.extra["learner_host"] = "driver" if learner_in_driver else "actor"
        namespace = f"qfleet-{session.run_id}" if inside_actor else None
        make = lambda: _topology(session, monitor, learner_in_driver, namespace, count_actors_memory=not local)
        return run.run(session, monitor, make, stop)


def _prepare_driver(out_dir: Path, local: bool, learner_in_driver: bool) -> None:
    """Before Ray starts: the worker environment, torch's import begun, the session recorded and its reaper."""
    if local:
        use_worker_env_here()  # before warm_up()'s thread reads it
    if learner_in_driver:
        warm_up()  # import torch while ray.init starts Ray's processes
    Path(out_dir).mkdir(parents=True, exist_ok=True)  # the CLI claimed it; a direct caller may not have
    if local:
        record_session(out_dir)  # the driver, before any Ray process exists
        start_reaper(out_dir)  # kills what a SIGKILLed driver's Ray leaves behind, from ray.init on


def _topology(
    session: run.Session, monitor: RunMonitor, learner_in_driver: bool, namespace: str | None, count_actors_memory: bool
) -> Topology:
    """The job's actors; on a cluster, their own processes' memory counted beside the driver's."""
    topology = Topology(session.config, session.run_dir, session.run_id, session.resume, learner_in_driver, namespace)
    warn_if_node_local(session.run_dir.root, topology.plan)
    if count_actors_memory:  # the actors' processes are not in this one's tree: each reports its own
        topology.locations.period_s = RSS_PERIOD_S
        monitor.count_memory_of(topology.locations.memory_mb, ACTORS_MEMORY_NOTE)
    return topology
