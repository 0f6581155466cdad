"""The Ray job: the one place that turns components into Ray actors.

Topology: `num_shards` WireShard actors, `num_collectors` Collector actors,
one Learner (deploy/job/learner_host.py: a thread of this driver with an
embedded local Ray, an actor on a cluster); the Evaluator runs in a thread of
collector 0's process (deploy/job/eval_host.py). The driver starts the actors, publishes
version 0, starts their loops, then every tick reads their counters, reports
progress, and stops everything at the budget or when the greedy evaluation
reaches the target.

Placement (which node, how many CPUs, GPUs and custom resources each actor
reserves) is decided by deploy/job/placement.py from the [placement] section and
the nodes Ray reports: on one node (the 2-core default) the collectors and
shards share one CPU and the learner has the driver's; on several, each role
has its own and is spread. Collectors (and a learner actor) are threaded actors
(max_concurrency=2): their loop runs in one thread while set_weights / stats
/ stop arrive on the other.
"""

from __future__ import annotations

import math
import os
import socket
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import ray
from ray.exceptions import RayActorError, RayTaskError

from actors.collector import Collector
from common import storage, wire
from common.config import Config
from deploy.job.allocator import ALLOCATOR_ENV, tune_allocator
from deploy.job.components import confirmation_of, env_info, exact_model_of, net_spec, seed_of
from deploy.job.errors import InputError, JobError, ResourceError, RunDirError
from deploy.job.eval_host import EvaluatingCollector
from deploy.job.learner_host import ActorLearner, DriverLearner, warm_up
from deploy.job.monitor import RSS_PERIOD_S, Counters, RunMonitor, replay_bytes_per_transition
from deploy.job.placement import Locations, cluster_nodes, driver_whereabouts, located, plan_placement
from deploy.job.ray_clients import RayTransport, RayWeightsPublisher, actor_restarts
from deploy.job.session import SESSION_FILE, driver_alive, reap_orphans, record_session, session_leftovers, start_reaper  # noqa: F401 (re-exported)
from deploy.job.signals import StopRequest, graceful_stop
from deploy.rundir import checkpoint
from deploy.rundir.checkpoint import RunState
from deploy.rundir.layout import snapshot_name
from replay.client import ShardedSink, ShardedSource
from replay.wire_shard import WireShard

TICK_S = 0.25
ACTORS_MEMORY_NOTE = (  # on a cluster each actor reports its memory as often as the driver reads its own
    "this driver's process tree, plus each qfleet actor's own process (collectors, shards, a learner actor) on "
    f"whichever node it runs, as it reports every {RSS_PERIOD_S:g} s; Ray's own processes on the nodes are not counted"
)
# The actor classes with where() (deploy/job/placement.py), under their own names.
PlacedShard, PlacedCollector, PlacedEvaluatingCollector = (
    located(WireShard),
    located(Collector),
    located(EvaluatingCollector),
)
POLL_TIMEOUT_S = 2.0  # a restarting actor's stats may take this long
STOP_TIMEOUT_S = 6.0
HURRIED_STOP_S = 0.5  # each wait of a stop after a second SIGINT
# Restarts of one collector in a row, each after less than a chunk of env steps: a crash loop.
MAX_FUTILE_RESTARTS = 5
DEATH_BURST_S = 5.0
INLINE_ARGS_BYTES = 1 << 20
# Worker processes use one BLAS/OpenMP thread each (2 cores, many processes),
# and glibc settings that reuse large freed buffers (deploy/job/allocator.py).
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", **ALLOCATOR_ENV}


class InsecureRayError(RuntimeError):
    """Asked to run Ray with token authentication turned off."""


def use_worker_env_here() -> None:
    """One BLAS/OpenMP thread in this process and, through the raylet it
    starts, in every local worker: cheaper than a runtime_env, which keeps Ray
    from using its prestarted workers. Set before any thread imports torch.
    This process's allocator, already running, is tuned directly."""
    for name, value in WORKER_ENV.items():
        os.environ.setdefault(name, value)
    tune_allocator()


# How long a cluster address may take to answer a TCP connect before the
# job is refused (nothing listening, a firewall, a typo).
ADDRESS_TIMEOUT_S = 5.0


def check_reachable(address: str, timeout_s: float = ADDRESS_TIMEOUT_S) -> None:
    """Raise ResourceError unless host:port (or ray://host:port) accepts a TCP
    connection within timeout_s. "auto" and "local" are left to Ray."""
    target = address[len("ray://") :] if address.startswith("ray://") else address
    if target in ("auto", "local") or ":" not in target:
        return
    host, _, port = target.rpartition(":")
    try:
        port_number = int(port)
    except ValueError:
        raise ResourceError(f"--address {address!r}: expected host:port or ray://host:port") from None
    try:
        with socket.create_connection((host.strip("[]"), port_number), timeout=timeout_s) as conn:
            speaks_grpc = _answers_http2(conn) if os.environ.get("RAY_USE_TLS", "0") in ("0", "") else True
    except OSError as e:
        reason = "no answer" if isinstance(e, socket.timeout) else (e.strerror or type(e).__name__)
        raise ResourceError(f"no Ray cluster answers at {address} ({reason} within {timeout_s:.0f}s)") from None
    if not speaks_grpc:
        raise ResourceError(
            f"{address} accepts connections but is not a Ray cluster (no gRPC answer within {timeout_s:.0f}s): "
            "is this the head's GCS port (6379 by default) or, with ray://, its client port (10001)?"
        )


# An HTTP/2 client's opening (RFC 9113 3.4): the preface, then an empty SETTINGS frame.
HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


def _answers_http2(conn: socket.socket) -> bool:
    """Whether the server on `conn` answers as gRPC does (Ray's GCS and its
    client server both are): its first frame is HTTP/2 SETTINGS (type 4). A
    port that is something else (a web server, a database) says otherwise
    or nothing, where ray.init would hang for 30-40 s."""
    try:
        conn.sendall(HTTP2_PREFACE)
        head = b""
        while len(head) < 9:
            part = conn.recv(9 - len(head))
            if not part:
                return False
            head += part
    except OSError:  # timed out, or reset
        return False
    return head[3] == 0x04


@contextmanager
def ray_session(address: str | None) -> Iterator[None]:
    """Connect to `address` (or RAY_ADDRESS), else start an embedded local Ray.

    A Ray already initialised in this process (a test fixture) is used as it
    is and left running; one started here is shut down on the way out.
    """
    if ray.is_initialized():
        yield
        return
    if os.environ.get("RAY_AUTH_MODE", "").lower() == "disabled":
        raise InsecureRayError(
            "RAY_AUTH_MODE=disabled: qfleet never runs Ray without token authentication "
            "(anyone who reaches its ports could run code); unset it"
        )
    address = address or os.environ.get("RAY_ADDRESS")
    if address:
        check_reachable(address)
        try:
            ray.init(
                address=address,
                runtime_env={"env_vars": {**WORKER_ENV, **storage.endpoint_environment()}},
                logging_level="WARNING",
                log_to_driver=worker_logs_to_terminal(),
            )
        except Exception as e:  # noqa: BLE001 - Ray raises many types here; the user needs one line
            first = (str(e).strip().splitlines() or [""])[0][:200]
            raise ResourceError(f"cannot join the Ray cluster at {address}: {type(e).__name__}: {first}") from None
    else:
        use_worker_env_here()
        with _minimal_ray_agents(), _lean_ray_head():
            _init_embedded()
    try:
        yield
    finally:
        ray.shutdown()


@contextmanager
def _minimal_ray_agents() -> Iterator[None]:
    """Start the embedded Ray's dashboard agent in Ray's own minimal mode.

    Ray runs the full agent (an HTTP server, metrics, aiohttp and the rest,
    about 80 MB and a second of start-up on 2 cores) whenever ray[default]'s
    packages import, which they do once the `cluster` extra is installed. An
    embedded job starts no dashboard and uses nothing of that agent, so for
    its start Ray is told those packages are missing, as with the plain
    `ray` package: ray.init + a first task took a median 3.1 s against 4.3 s
    (4 starts each, interleaved), and the default job's peak went from about
    1,140 to 1,070-1,110 MB. Ray decides it in one function of its own
    (ray._private.utils.get_dashboard_dependency_error); where it is absent,
    nothing changes."""
    import ray._private.utils as ray_utils

    original = getattr(ray_utils, "get_dashboard_dependency_error", None)
    if original is None:
        yield
        return
    ray_utils.get_dashboard_dependency_error = lambda: ImportError("qfleet: an embedded job needs no dashboard")
    try:
        yield
    finally:
        ray_utils.get_dashboard_dependency_error = original


@contextmanager
def _lean_ray_head() -> Iterator[None]:
    """Start the embedded Ray without three head processes a one-machine job
    never uses: the autoscaler's monitor (nothing to scale), the log monitor
    (it only forwards worker output to the terminal, off unless
    QFLEET_WORKER_LOGS=1; the workers' logs are written to disk without it)
    and the API server behind the dashboard, `ray job submit` and the state
    API (none of which an embedded job serves; a cluster's head keeps all
    three). Measured side by side (ray.init with an actor, 2 starts each):
    about 295 MB less summed RSS (459 against 755 MB of Ray's processes).
    Ray has no ray.init argument for them, so the parameters it builds are
    amended as it builds them (ray._private, pinned with ray==2.61.0; where
    those names are absent, nothing changes)."""
    import ray._private.node as ray_node
    import ray._private.parameter as ray_parameter

    params_init = getattr(ray_parameter.RayParams, "__init__", None)
    start_api_server = getattr(ray_node.Node, "start_api_server", None)
    if params_init is None or start_api_server is None:
        yield
        return
    keep_log_monitor = worker_logs_to_terminal()

    def lean_params(self, *args, **kwargs):
        params_init(self, *args, **kwargs)
        self.no_monitor = True
        if not keep_log_monitor:
            self.include_log_monitor = False

    ray_parameter.RayParams.__init__ = lean_params
    ray_node.Node.start_api_server = lambda self, **kwargs: None
    try:
        yield
    finally:
        ray_parameter.RayParams.__init__ = params_init
        ray_node.Node.start_api_server = start_api_server


def worker_logs_to_terminal() -> bool:
    """Whether Ray's workers' output reaches this terminal: only with
    QFLEET_WORKER_LOGS=1. Otherwise a worker that crashes (an env module it
    cannot import: SIGABRT, "Fatal Python error") prints dozens of lines
    before qfleet's one; its logs stay on disk in Ray's session directory
    (/tmp/ray/session_latest/logs on this machine), and what matters reaches
    the driver anyway (counters, errors, summary.json)."""
    return os.environ.get("QFLEET_WORKER_LOGS", "") == "1"


def _init_embedded() -> None:
    ray.init(
        log_to_driver=worker_logs_to_terminal(),
        num_cpus=max(2, os.cpu_count() or 2),
        include_dashboard=False,  # and the dashboard's server would bind 127.0.0.1 only
        dashboard_host="127.0.0.1",
        object_store_memory=256 * 1024**2,
        logging_level="WARNING",
        # A collector's chunk (49 bytes a transition) travels inline in the
        # call up to this size, skipping the object store's extra steps
        # (docs/DESIGN.md, chunks). A cluster sets RAY_max_direct_call_object_size.
        _system_config={"max_direct_call_object_size": INLINE_ARGS_BYTES},
    )


def warn_if_node_local(root: str | Path, plan) -> None:
    """A run directory on this machine's disk, on a cluster of several nodes:
    a shard on another node writes its snapshot to that node's disk, where
    neither its restart elsewhere nor `qfleet resume` here can read it. Said
    once, not refused: a shared filesystem mounted at the same path on every
    node is fine, and nothing here can tell the two apart."""
    if storage.is_uri(root) or len(plan.nodes) < 2:
        return
    print(
        f"qfleet: warning: the run directory {root} is a local path and the cluster has {len(plan.nodes)} nodes: unless it "
        "is on a filesystem every node mounts there, replay snapshots stay on each shard's node; use --out s3://BUCKET/PREFIX "
        "(run storage every node can reach)",
        file=sys.stderr,
        flush=True,
    )


def _last_line(text: str) -> str:
    """The last non-empty line of a worker's traceback: its exception."""
    lines = [l.strip() for l in str(text).splitlines() if l.strip()]
    line = lines[-1] if lines else str(text)
    # "common.envs.EnvError: env 'x': ..." -> "EnvError: env 'x': ..."
    head, sep, rest = line.partition(": ")
    return f"{head.rsplit('.', 1)[-1]}{sep}{rest}" if sep else line


class Topology:
    """The actors of one job, created from their own config sections.

    Collectors and shards restart when their process dies (Ray's
    max_restarts): a restarted collector is given its loop again, with its
    old counters and the newest weights the learner published (so it never
    waits for a version that may not come); a restarted shard reloads its
    latest snapshot (written every run.snapshot_period_s) if this run wrote
    it. The job's counters stay monotone across restarts. A collector that
    cannot start (its env does not import in a worker), or keeps dying
    before it has stepped a chunk, stops the job with one line instead of a crash loop.
    """

    def __init__(
        self,
        config: Config,
        out_dir: Path,
        run_id: str,
        resume: tuple[bytes, RunState] | None = None,
        learner_in_driver: bool = True,
        storage_root: str | None = None,
        namespace: str | None = None,
    ):
        info = env_info(config)
        spec = net_spec(config, info)
        a, r, l = config.actors, config.replay, config.learner
        self.config, self.out_dir, self.resume = config, Path(out_dir), resume
        self.run_id = run_id
        # Where each actor runs and what it reserves: deploy/job/placement.py (a PlacementError names what no node has).
        here = ray.get_runtime_context().get_node_id()
        nodes = cluster_nodes()
        if ray.util.get_current_placement_group() is not None:
            # A sweep's trial (deploy/job/sweep.py): its placement group, on this node, holds the whole job;
            # actors without a strategy of their own are placed in it.
            nodes = [n for n in nodes if n.node_id == here]
        self.plan = plan_placement(config, nodes, learner_in_driver, here)
        self.locations = Locations()
        # Ray records an event per actor call in the GCS for its dashboard; at
        # thousands of calls a second that grows the GCS by ~0.5 MB/s.
        quiet = {"enable_task_events": False}
        # Named actors are unique per Ray namespace: the trials of a sweep, jobs of one Ray, each take their own.
        own = {"namespace": namespace} if namespace else {}
        restartable = {"max_restarts": -1, "max_task_retries": 0, **quiet}
        root = storage_root or str(
            Path(out_dir).resolve()
        )  # where every node can reach, ideally: see warn_if_node_local
        self.snapshot_paths = [storage.join(root, snapshot_name(j)) for j in range(r.num_shards)]
        self.shards = [
            ray.remote(PlacedShard)
            .options(**self.plan.shards[j].ray_options(), name=f"qfleet-shard-{j}", **own, **restartable)
            .remote(
                r,
                info.obs,
                seed_of(config, "shard", j),
                self.snapshot_paths[j],
                num_actions=info.num_actions,
                run_id=run_id,
            )
            for j in range(r.num_shards)
        ]
        transport = RayTransport(self.shards)
        collector_names = [f"qfleet-collector-{i}" for i in range(a.num_collectors)]
        source = ShardedSource(
            transport, l.batch_size, l.batches_per_call, r.beta, l.prefetch, seed_of(config, "sampler")
        )
        publisher = RayWeightsPublisher(collector_names, namespace)
        learner_args = (l, spec, source, publisher, seed_of(config, "learner"))
        # A learner actor is created first (its start, importing torch, is the
        # slowest); one in the driver last, as it may wait for warm_up()'s import.
        self.learner: DriverLearner | ActorLearner | None = (
            None
            if learner_in_driver
            else ActorLearner(
                *learner_args,
                options={**self.plan.learner.ray_options(), **own, **quiet},
                before_publish=self._on_learner_restart,
            )
        )
        # Collector 0 also evaluates (deploy/job/eval_host.py), in a thread of its process.
        evaluation = dict(
            episodes=config.run.eval_episodes,
            epsilon=config.run.eval_epsilon,
            seed=seed_of(config, "evaluator"),
            period_s=config.run.eval_period_s,
            exact=exact_model_of(config),
            **confirmation_of(config),
        )
        self.collectors = [
            ray.remote(PlacedEvaluatingCollector if i == 0 else PlacedCollector)
            .options(**self.plan.collectors[i].ray_options(), max_concurrency=2, name=name, **own, **restartable)
            .remote(
                config.env,
                a,
                spec,
                i,
                seed_of(config, "collector", i),
                r.compression,
                *([evaluation] if i == 0 else []),
            )
            for i, name in enumerate(collector_names)
        ]
        if self.learner is None:
            try:
                self.learner = DriverLearner(*learner_args)
            except BaseException:
                for actor in [*self.collectors, *self.shards]:  # named: they would outlive a failed start
                    ray.kill(actor, no_restart=True)
                raise
        self.sinks = [
            ShardedSink(transport, a.max_inflight_inserts, first_shard=i, home=self.plan.home_shards(i))
            for i in range(a.num_collectors)
        ]
        self.loops: dict = {}  # run() ref -> collector index
        self._eval_call = None  # collector 0's eval_results() in flight
        self.collector_restarts = [0] * a.num_collectors
        # Restarts in a row with less than a chunk of env steps seen in between:
        # a crash loop past MAX_FUTILE_RESTARTS.
        self._futile_restarts = [0] * a.num_collectors
        self._last_death = [-math.inf] * a.num_collectors  # monotonic time of each collector's last failed call
        self._ray_restarts = [0] * a.num_collectors  # Ray's restart count at each collector's last death
        self.shard_restarts = [0] * r.num_shards
        # The process each collector's stats are accepted from: after a
        # restart, the new one's only once it has been given its old counters.
        self._collector_pids: list[int | None] = [None] * a.num_collectors
        self._last_progress = [
            resume[1].collectors[i] if resume else {"env_steps": 0, "episodes": 0, "rng": ""}
            for i in range(a.num_collectors)
        ]
        # Until a collector's loop has restored its counters, the ones it continues from.
        self.last_collector_stats: list[dict] = [
            {
                "index": i,
                "env_steps": p["env_steps"],
                "episodes": p["episodes"],
                "policy_version": -1,
                "weight_updates": 0,
                "epsilon": None,
                "mean_return": None,
                "pid": None,
                "env_failures": 0,
                "refused_weights": 0,
            }
            for i, p in enumerate(self._last_progress)
        ]
        self._steps_at_restart = [p["env_steps"] for p in self._last_progress]
        self.last_shard_stats: list[dict] = [
            {"size": 0, "refused_inserts": 0, "refused_samples": 0, "pid": None} for _ in self.shards
        ]
        self._snapshot_calls: list = []
        self._last_snapshot = time.monotonic()
        self.snapshot_errors: list[str] = []

    def start(self) -> None:
        if self.resume is not None:
            self.learner.restore(self.resume[0])
        self.learner.publish()  # the first version before anyone collects
        for i in range(len(self.collectors)):
            self._start_collector(i, self.resume[1].collectors[i] if self.resume else None)
        self.learner.start()
        self.locations.ask(
            {
                **{("collector", i): c for i, c in enumerate(self.collectors)},
                **{("shard", j): s for j, s in enumerate(self.shards)},
                **({("learner", 0): self.learner.handle} if isinstance(self.learner, ActorLearner) else {}),
            }
        )

    def _on_learner_restart(self) -> None:
        """A learner actor restored from its checkpoint publishes lower versions
        than the collectors hold: they take the next one whatever its number."""
        calls = [c.rewind_weights.remote() for c in self.collectors]
        ray.wait(
            calls, num_returns=len(calls), timeout=POLL_TIMEOUT_S
        )  # a restarting collector starts from none anyway
        self.locations.again(("learner", 0), self.learner.handle)

    def _start_collector(self, i: int, progress: dict | None) -> None:
        """Its loop, with the counters it continues from and the newest weights
        (a restarted process would otherwise wait for the next version)."""
        for ref in self.learner.latest_weights():
            self.collectors[i].set_weights.remote(ref)
        self.loops[self.collectors[i].run.remote(self.sinks[i], progress)] = i

    def check_loops(self) -> None:
        """Give a restarted collector its loop again; raise for any other loop that ended."""
        self.learner.check()
        done, _ = ray.wait(list(self.loops), num_returns=len(self.loops), timeout=0)
        for ref in done:
            i = self.loops.pop(ref)
            try:
                ray.get(ref)
            except RayActorError as e:
                if e.actor_init_failed:  # its constructor raised: restarting cannot help
                    line = _last_line(e.error_msg)
                    if "EnvError" in line:
                        raise InputError(
                            f"the collector {i} cannot make its env in a Ray worker: {line.partition(': ')[2]}"
                        ) from None
                    raise JobError(f"the collector {i} cannot start: {line}") from None
                self._on_collector_death(i, e)
                continue
            except RayTaskError as e:
                raise JobError(f"the collector {i} failed: {_last_line(str(e.cause))}") from None
            raise JobError(f"the collector {i} loop ended before it was told to stop")

    def _on_collector_death(self, i: int, error: RayActorError) -> None:
        """Its loop's call failed: its process died and Ray is restarting it.
        One restart is counted until a new process reports (a call can also
        fail on a process that is still coming up: not a second restart). The
        new process continues the old one's counters (and so its schedule)."""
        if self._collector_pids[i] is not None or self.collector_restarts[i] == 0:
            self.collector_restarts[i] += 1
        old = self.last_collector_stats[i]
        if not self._same_death(i):
            # Less than a chunk of steps: the process gave the replay nothing.
            # Not "no step at all": steps are the last ones polled, so whether a
            # process that steps a little and dies is seen stepping is chance.
            futile = old["env_steps"] - self._steps_at_restart[i] < self.config.actors.chunk_size
            self._futile_restarts[i] = self._futile_restarts[i] + 1 if futile else 0
        self._steps_at_restart[i] = old["env_steps"]
        if self._futile_restarts[i] >= MAX_FUTILE_RESTARTS:
            raise JobError(
                f"the collector {i} keeps dying: {self._futile_restarts[i]} restarts in a row, "
                f"each after less than a chunk ({self.config.actors.chunk_size} env steps) "
                f"(last: {_last_line(error.error_msg)[:200]})"
            )
        self._collector_pids[i] = None
        self._start_collector(i, {"env_steps": old["env_steps"], "episodes": old["episodes"], "rng": ""})
        self.locations.again(("collector", i))  # Ray may have restarted it on another node

    def _same_death(self, i: int) -> bool:
        """Whether this failed call is one more sign of a death already counted.
        Calls go on reaching a process Ray has not yet seen die (a lost node
        is declared dead seconds to a minute after its calls fail): while
        Ray's restart count has not moved, it is the same death. A crash loop
        moves it at every death, however fast, and no process of it may ever
        answer a poll. Where Ray's count cannot be read: failures within
        DEATH_BURST_S with no new process reporting in between."""
        restarts = actor_restarts(self.collectors[i])
        if restarts is not None:
            self.collector_restarts[i] = max(self.collector_restarts[i], restarts)
            same, self._ray_restarts[i] = restarts == self._ray_restarts[i], restarts
            return same
        now = time.monotonic()
        same = self._collector_pids[i] is None and now - self._last_death[i] < DEATH_BURST_S
        self._last_death[i] = now
        return same

    def snapshot_if_due(self) -> None:
        """Every run.snapshot_period_s, each shard writes its snapshot (one round at a time)."""
        if time.monotonic() - self._last_snapshot < self.config.run.snapshot_period_s:
            return
        pending = (
            ray.wait(self._snapshot_calls, num_returns=len(self._snapshot_calls), timeout=0)[1]
            if self._snapshot_calls
            else []
        )
        if pending:
            return  # the previous round is still writing
        self._last_snapshot = time.monotonic()
        self._snapshot_calls = [shard.save.remote() for shard in self.shards]

    def checkpoint(self, elapsed_s: float, best_eval_return: float | None) -> None:
        """Learner state, counters and fresh replay snapshots, all written atomically."""
        snapshots = [shard.save.remote() for shard in self.shards]
        learner_state = self.learner.save()
        updates = wire.require(wire.decode(learner_state, checkpoint.LEARNER_KIND), "updates", int, "learner")
        progress = self._gather([c.progress.remote() for c in self.collectors], self._last_progress)
        self._last_progress = progress
        done, _ = ray.wait(snapshots, num_returns=len(snapshots), timeout=STOP_TIMEOUT_S / 2)
        self.snapshot_errors = []
        for j, ref in enumerate(snapshots):
            if ref not in done:
                self.snapshot_errors.append(f"shard {j}: snapshot not written in time")
                continue
            try:
                ray.get(ref)
            except (RayActorError, RayTaskError) as e:
                self.snapshot_errors.append(f"shard {j}: {_last_line(str(e))}")
        try:
            checkpoint.write(
                self.out_dir, learner_state, RunState(updates, progress, elapsed_s, best_eval_return, self.run_id)
            )
        except OSError as e:
            raise RunDirError(
                f"{self.out_dir}: cannot write the checkpoint ({e.strerror or e}); the previous one is intact"
            ) from None

    def _gather(self, refs: list, last: list[dict]) -> list[dict]:
        """Each answer, or the last one known for an actor that cannot answer now."""
        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=POLL_TIMEOUT_S)
        out = []
        for ref, previous in zip(refs, last):
            try:
                out.append(ray.get(ref) if ref in ready else previous)
            except RayActorError:
                out.append(previous)
        return out

    def poll(self) -> tuple[Counters, list[dict]]:
        if self._eval_call is None:  # asked first: it is answered while the stats are gathered
            self._eval_call = self.collectors[0].eval_results.remote()
        answers = self._gather([c.stats.remote() for c in self.collectors], self.last_collector_stats)
        collectors = []
        for i, (old, new) in enumerate(zip(self.last_collector_stats, answers)):
            if new is old:  # no answer (a process restarting): the dead one's stats must not be taken as its
                collectors.append(old)
                continue
            if self._collector_pids[i] is None or new["pid"] == self._collector_pids[i]:
                if self._collector_pids[i] is None and new["env_steps"] < old["env_steps"]:
                    collectors.append(old)  # a new process not yet given its old counters
                    continue
                self._collector_pids[i] = new["pid"]
                collectors.append(new)
            else:
                collectors.append(old)  # a restarted process check_loops has not handled yet
        self.last_collector_stats = collectors
        shards = self._poll_shards()
        learner = self.learner.stats()
        self.locations.collect()
        evals = self._eval_results()
        counters = Counters(
            env_steps=sum(c["env_steps"] for c in collectors),
            updates=learner["updates"],
            replay_size=sum(s["size"] for s in shards),
            # A restarting collector reports version -1 until its first weights.
            # A restored learner (restarted in place) is briefly behind the version collectors act with.
            policy_lag=max(
                0,
                learner["updates"]
                - min((c["policy_version"] for c in collectors if c["policy_version"] >= 0), default=0),
            ),
            scalars={
                **{k: v for k, v in learner.items() if k.startswith(("losses/", "timers/", "replay/"))},
                "actors/episodes": sum(c["episodes"] for c in collectors),
                "actors/restarts": sum(self.collector_restarts),
                "actors/env_failures": sum(c.get("env_failures", 0) for c in collectors),
                "actors/refused_weights": sum(c.get("refused_weights", 0) for c in collectors),
                "replay/restarts": sum(self.shard_restarts),
                **({"learner/restarts": self.learner.restarts} if isinstance(self.learner, ActorLearner) else {}),
                "replay/refused_inserts": sum(s["refused_inserts"] for s in shards),
                "replay/refused_samples": sum(s["refused_samples"] for s in shards),
            },
        )
        returns = [c["mean_return"] for c in collectors if c["mean_return"] is not None]
        if returns:
            counters.scalars["charts/episodic_return"] = sum(returns) / len(returns)
        return counters, evals

    def _eval_results(self) -> list[dict]:
        """Collector 0's evaluations since the last answer. An unanswered call
        stays pending for the next tick: its answer drains the results."""
        if not ray.wait([self._eval_call], timeout=POLL_TIMEOUT_S)[0]:
            return []
        ref, self._eval_call = self._eval_call, None
        try:
            return ray.get(ref)
        except RayActorError:  # collector 0 died (Ray restarts it, and its evaluator): its pending results died with it
            return []
        except RayTaskError as e:
            raise JobError(f"the evaluator failed: {_last_line(str(e.cause))}") from None

    def _poll_shards(self) -> list[dict]:
        shards = self._gather([s.stats.remote() for s in self.shards], self.last_shard_stats)
        for j, (old, new) in enumerate(zip(self.last_shard_stats, shards)):
            if old["pid"] is not None and new["pid"] != old["pid"]:
                # A new process: Ray restarted it, once or more between two polls (its own count says).
                self.shard_restarts[j] = max(self.shard_restarts[j] + 1, actor_restarts(self.shards[j]) or 0)
                self.locations.again(("shard", j))
        self.last_shard_stats = shards
        return shards

    def report(self) -> dict:
        """What summary.json says about the actors, and where each one ran."""
        self._poll_shards()
        # Ray's own restart counts, where it gives them: a process killed
        # again before any poll saw it is a restart no poll could count.
        for counts, actors in ((self.collector_restarts, self.collectors), (self.shard_restarts, self.shards)):
            for k, actor in enumerate(actors):
                counts[k] = max(counts[k], actor_restarts(actor) or 0)
        self.locations.collect(timeout_s=POLL_TIMEOUT_S / 2)
        if isinstance(self.learner, ActorLearner):
            learner = {"host": "actor", **self.locations.of(("learner", 0)), **self.learner.report()}
        else:
            learner = {"host": "driver", **{k: v for k, v in driver_whereabouts().items() if k != "pid"}}
        return {
            "collectors": [
                {
                    **{
                        k: c.get(k)
                        for k in ("index", "env_steps", "policy_version", "weight_updates", "epsilon", "env_failures")
                    },
                    "home_shards": self.plan.home_shards(i) or list(range(len(self.shards))),
                    "stored_per_shard": c.get("stored_per_shard"),
                    "restarts": self.collector_restarts[i],
                    **self.locations.of(("collector", i)),
                }
                for i, c in enumerate(self.last_collector_stats)
            ],
            "shards": [
                {
                    "index": j,
                    "size": s["size"],
                    "bytes": s.get("bytes", 0),
                    "inserted": s.get("inserted", 0),
                    "restarts": self.shard_restarts[j],
                    "restored_items": s.get("restored_items", 0),
                    "restore_error": s.get("restore_error"),
                    **self.locations.of(("shard", j)),
                }
                for j, s in enumerate(self.last_shard_stats)
            ],
            "learner": learner,
            # What the replay holds in memory per transition (images: frames once, lz4 if configured).
            "replay_bytes_per_transition": replay_bytes_per_transition(self.last_shard_stats),
            "placement": self.plan.describe(),
            "moved": self.locations.moves,
            "snapshot_errors": self.snapshot_errors,
        }

    def stop(self, hurry: bool = False) -> None:
        """Ask every loop to end and wait for them (bounded; briefly when hurried).

        Collectors first: while the learner still samples, the rate limiter
        takes their last chunks, so none is left waiting on a refused insert.
        """
        timeout = HURRIED_STOP_S if hurry else STOP_TIMEOUT_S / 2
        for collector in self.collectors:
            collector.stop.remote()
        ray.wait(list(self.loops), num_returns=len(self.loops), timeout=timeout)
        self.learner.stop(timeout)

    def kill(self) -> None:
        self.learner.kill()
        for actor in [*self.collectors, *self.shards]:
            ray.kill(actor, no_restart=True)


def run_ray(
    config: Config,
    out_dir: Path,
    start_time: float,
    address: str | None = None,
    resume: tuple[bytes, RunState] | None = None,
    learner_in_driver: bool | None = None,
    stop: StopRequest | None = None,
    storage_root: str | None = None,
    on_eval: Callable[[dict], None] | None = None,
) -> dict:
    """Run (or, with `resume`, continue) a job; returns summary.json's content.

    learner_in_driver (None: decide here): the learner runs in this process
    with a local Ray (started here, or one already initialised here), as an
    actor when connecting to a cluster. stop: the CLI's StopRequest, installed
    before Ray starts (else one is installed here). A failure raises JobError
    (or RunDirError, InputError) after summary.json recorded it as failed.
    storage_root: an object store URI out_dir is the local copy of
    (deploy/rundir/storage.py): the shards write their snapshots there.
    on_eval: called with RunMonitor.progress() after each evaluation (a
    sweep's trial reports it to Ray Tune). Run inside a Ray actor (a sweep's
    trial), the job uses that actor's Ray and placement group as they are."""
    inside_actor = ray.is_initialized() and ray.get_runtime_context().get_actor_id() is not None
    local = not (address or os.environ.get("RAY_ADDRESS") or inside_actor)
    if learner_in_driver is None:
        learner_in_driver = local
    if local:
        use_worker_env_here()  # before warm_up()'s thread reads it
    if learner_in_driver:
        warm_up()  # import torch while ray.init starts Ray's processes
    Path(out_dir).mkdir(parents=True, exist_ok=True)  # the CLI claimed it; a direct caller may not have
    earlier_s = resume[1].elapsed_s if resume is not None else 0.0
    run_id = (resume[1].run_id if resume is not None else None) or uuid.uuid4().hex
    if local:
        record_session(out_dir)  # the driver, before any Ray process exists
        start_reaper(out_dir)  # kills what a SIGKILLed driver's Ray leaves behind, from ray.init on
    with graceful_stop(stop) as stop, ray_session(address):
        stop.reinstall()  # ray.init took SIGTERM
        record_session(out_dir)  # now with its Ray's processes
        monitor = RunMonitor(config, out_dir, start_time, earlier_s=earlier_s, storage_root=storage_root)
        monitor.on_eval_listener = on_eval
        if resume is not None:
            run_state = resume[1]
            monitor.best_eval = run_state.best_eval_return
            monitor.extra["resumed_at"] = {
                "updates": run_state.updates,
                "env_steps": sum(c["env_steps"] for c in run_state.collectors),
                "elapsed_s": earlier_s,
            }
        monitor.extra["run_id"] = run_id
        monitor.extra["learner_host"] = "driver" if learner_in_driver else "actor"
        topology = None
        try:
            topology = Topology(
                config,
                out_dir,
                run_id,
                resume,
                learner_in_driver,
                storage_root=storage_root,
                namespace=f"qfleet-{run_id}" if inside_actor else None,
            )
            warn_if_node_local(out_dir if storage_root is None else storage_root, topology.plan)
            if not local:  # the actors' processes are not in this one's tree: each reports its own
                topology.locations.period_s = RSS_PERIOD_S
                monitor.count_memory_of(topology.locations.memory_mb, ACTORS_MEMORY_NOTE)
            _drive(config, topology, monitor, stop, earlier_s)
        except (JobError, RunDirError, InputError, ResourceError) as e:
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
    last_checkpoint = time.monotonic()
    topology.start()
    while monitor.should_stop(stop.is_set()) is None:
        time.sleep(TICK_S)
        topology.check_loops()
        topology.snapshot_if_due()
        counters, evals = topology.poll()
        monitor.counters = counters
        for result in evals:
            monitor.on_eval(result)
        monitor.tick(counters)
        if time.monotonic() - last_checkpoint >= config.run.checkpoint_period_s:
            topology.checkpoint(earlier_s + monitor.elapsed(), monitor.best_eval)
            last_checkpoint = time.monotonic()
    topology.stop(hurry=stop.hurry.is_set())
    # The counters at the stop, not the last tick's: summary.json and the
    # final checkpoint then agree.
    counters, evals = topology.poll()
    monitor.counters = counters
    for result in evals:
        monitor.on_eval(result)
    if not stop.hurry.is_set():
        topology.checkpoint(earlier_s + monitor.elapsed(), monitor.best_eval)  # the final one
