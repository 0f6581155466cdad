"""A job's components as Ray actors: `num_shards` WireShard actors,
`num_collectors` Collector actors, or threads of CollectorHost actors with
actors.collectors_per_process > 1 (collector 0 also evaluates, in a thread),
one learner (a thread of the driver with an embedded Ray, an actor on a
cluster), placed by deploy/job/ray/placement.py; their loops started, polled,
restarted after a death, saved for a checkpoint and stopped: a `Job` that
deploy/job/run.py drives, as it drives --local's. docs/DESIGN.md's data
flow says how they meet."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, cast

import ray
from ray.actor import ActorHandle
from ray.exceptions import RayActorError, RayTaskError

from actors.collector import Collector
from common import storage
from common.config import Config
from deploy.job import run
from deploy.job.components import Assembly
from deploy.job.errors import InputError, JobError
from deploy.job.monitor import Counters, Every
from deploy.job.ray.collector_host import CollectorHost, HostedCollector, host_demand, host_groups, process_of
from deploy.job.ray.collector_record import CollectorRecord
from deploy.job.ray.eval_host import EvaluatingCollector
from deploy.job.ray.learner_host import ActorLearner, DriverLearner
from deploy.job.ray.locations import Locations, driver_whereabouts, located
from deploy.job.ray.placement import Plan, cluster_nodes, plan_placement
from deploy.job.ray.ray_clients import RayTransport, RayWeightsPublisher, actor_restarts
from deploy.job.ray.stalls import STALL_LIMIT, Calls, StallWatch
from deploy.rundir.checkpoint import RunState
from deploy.rundir.layout import snapshot_name
from deploy.rundir.run_dir import RunDir
from replay.client import ShardedSink, ShardedSource
from replay.wire_shard import WireShard

# The actor classes with where() (deploy/job/ray/locations.py), under their own names.
PlacedShard, PlacedCollector, PlacedEvaluatingCollector, PlacedCollectorHost = (
    located(WireShard),
    located(Collector),
    located(EvaluatingCollector),
    located(CollectorHost),
)

# What ActorClass.remote() is typed to give (Ray's ActorProxy): the handle, or
# the class, whose methods stand for the handle's.
Actor = ActorHandle[Any] | type[Any]
CollectorActor = Actor | HostedCollector  # a collector's own actor, or one of a host's

TICK_S = 0.25  # the driver's poll of the actors
POLL_TIMEOUT_S = 2.0  # a restarting actor's stats may take this long


STOP_TIMEOUT_S = 6.0


HURRIED_STOP_S = 0.5  # each wait of a stop after a second SIGINT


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


def _plan(config: Config, learner_in_driver: bool) -> Plan:
    """Where each actor runs and what it reserves: deploy/job/ray/placement.py (a PlacementError names what no node has)."""
    here = ray.get_runtime_context().get_node_id()
    nodes = cluster_nodes()
    if ray.util.get_current_placement_group() is not None:
        # A sweep's trial (deploy/job/sweep/sweep.py): its placement group, on this node, holds the whole job;
        # actors without a strategy of their own are placed in it.
        nodes = [n for n in nodes if n.node_id == here]
    return plan_placement(config, nodes, learner_in_driver, here)


class _ActorOptions:
    """The Ray options every actor of the job shares."""

    def __init__(self, namespace: str | None):
        # Ray records an event per actor call in the GCS for its dashboard; at
        # thousands of calls a second that grows the GCS by ~0.5 MB/s.
        self.quiet = {"enable_task_events": False}
        # Named actors are unique per Ray namespace: the trials of a sweep, jobs of one Ray, each take their own.
        self.own = {"namespace": namespace} if namespace else {}

    def restartable(self) -> dict:
        """A collector's or shard's: Ray restarts its process, the driver gives it its work again."""
        return {**self.own, "max_restarts": -1, "max_task_retries": 0, **self.quiet}


def _kill_all(actors: list[CollectorActor]) -> None:
    """Each of their processes, once (a host once, not once for each of its collectors)."""
    for process in {id(process_of(a)): process_of(a) for a in actors}.values():
        # ray.kill takes the ActorHandle that ActorClass.remote() is typed as only in part.
        ray.kill(cast(ActorHandle, process), no_restart=True)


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
        run_dir: RunDir,
        run_id: str,
        resume: tuple[bytes, RunState] | None = None,
        learner_in_driver: bool = True,
        namespace: str | None = None,
    ):
        parts = Assembly.of(config, run_id)
        self.config, self.out_dir, self.resume = config, run_dir.path, resume
        self.run_id = run_id
        self.plan = _plan(config, learner_in_driver)
        self.locations = Locations()
        options = _ActorOptions(namespace)
        self.shards: list[Actor] = self._make_shards(parts, run_dir, options)
        transport = RayTransport(self.shards)
        # The named actors weights go to: each collector, or each host of several (actors.collectors_per_process).
        a = config.actors
        self.hosts = host_groups(a.num_collectors, a.collectors_per_process) if a.collectors_per_process > 1 else []
        collector_names = (
            [f"qfleet-collectors-{g.start}-{g.stop - 1}" for g in self.hosts]
            if self.hosts
            else [f"qfleet-collector-{i}" for i in range(a.num_collectors)]
        )
        source = ShardedSource(transport, prefetch=config.learner.prefetch, **parts.sampler())
        learner_args = parts.learner(source, RayWeightsPublisher(collector_names, namespace))
        # A learner actor is created first (its start, importing torch, is the
        # slowest); one in the driver last, as it may wait for warm_up()'s import.
        actor_learner: ActorLearner | None = None
        if not learner_in_driver:
            assert self.plan.learner is not None, "plan_placement plans a learner actor unless it is in the driver"
            actor_learner = ActorLearner(
                **learner_args,
                options={**self.plan.learner.ray_options(), **options.own, **options.quiet},
                before_publish=self._on_learner_restart,
            )
        self.collectors: list[CollectorActor] = self._make_collectors(parts, collector_names, options)
        self.learner: DriverLearner | ActorLearner = actor_learner or self._driver_learner(learner_args)
        self.sinks = [
            ShardedSink(transport, config.actors.max_inflight_inserts, first_shard=i, home=self.plan.home_shards(i))
            for i in range(config.actors.num_collectors)
        ]
        self._init_bookkeeping(config, resume)

    def _make_shards(self, parts: Assembly, run_dir: RunDir, options: _ActorOptions) -> list[Actor]:
        root = run_dir.shared_root  # where every node can reach, ideally: see warn_if_node_local
        return [
            ray.remote(PlacedShard)
            .options(**self.plan.shards[j].ray_options(), name=f"qfleet-shard-{j}", **options.restartable())
            .remote(**parts.shard(j), snapshot_path=storage.join(root, snapshot_name(j)))
            for j in range(self.config.replay.num_shards)
        ]

    def _make_collectors(self, parts: Assembly, names: list[str], options: _ActorOptions) -> list[CollectorActor]:
        # Collector 0 also evaluates (deploy/job/ray/eval_host.py), in a thread of its process.
        evaluation = parts.evaluation(period_s=self.config.run.eval_period_s)
        if self.hosts:
            return self._make_hosts(parts, names, options, evaluation)
        return [
            ray.remote(PlacedEvaluatingCollector if i == 0 else PlacedCollector)
            .options(**self.plan.collectors[i].ray_options(), max_concurrency=2, name=name, **options.restartable())
            .remote(**parts.collector(i), **({"evaluation": evaluation} if i == 0 else {}))
            for i, name in enumerate(names)
        ]

    def _make_hosts(
        self, parts: Assembly, names: list[str], options: _ActorOptions, evaluation: dict
    ) -> list[CollectorActor]:
        """Collectors in hosts of actors.collectors_per_process, each host one process with a thread a loop
        and four for the driver's calls (each tick asks every collector for its stats; weights need not wait
        behind them); the first host's first collector evaluates."""
        collectors: list[CollectorActor] = []
        for group, name in zip(self.hosts, names):
            demand = host_demand([self.plan.collectors[i] for i in group])
            host: Actor = (
                ray.remote(PlacedCollectorHost)
                .options(**demand.ray_options(), max_concurrency=len(group) + 4, name=name, **options.restartable())
                .remote([parts.collector(i) for i in group], evaluation if group.start == 0 else None)
            )
            collectors += [HostedCollector(host, slot) for slot in range(len(group))]
        return collectors

    def _driver_learner(self, learner_args: dict) -> DriverLearner:
        try:
            return DriverLearner(**learner_args)
        except BaseException:
            _kill_all([*self.collectors, *self.shards])  # named: they would outlive a failed start
            raise

    def _init_bookkeeping(self, config: Config, resume: tuple[bytes, RunState] | None) -> None:
        """What the driver keeps of the actors: their loops, last counters, restarts, snapshots and stalls."""
        a, r = config.actors, config.replay
        self.loops: dict = {}  # run() ref -> collector index
        self._eval_call: ray.ObjectRef | None = None  # collector 0's eval_results() in flight
        self._last_progress = [
            resume[1].collectors[i] if resume else {"env_steps": 0, "episodes": 0, "rng": ""}
            for i in range(a.num_collectors)
        ]
        self.records = [CollectorRecord.starting(i, p) for i, p in enumerate(self._last_progress)]
        self.shard_restarts = [0] * r.num_shards
        self.last_shard_stats: list[dict] = [
            {"size": 0, "refused_inserts": 0, "refused_samples": 0, "pid": None} for _ in range(r.num_shards)
        ]
        self._snapshot_calls: list = []
        self._snapshot_round_at = 0.0  # when (monotonic) the latest round of snapshots was asked for
        self._snapshots = Every(config.run.snapshot_period_s)
        self.snapshot_errors: list[str] = []
        self._snapshot_failure_said = False
        # One stats call in flight per actor; a component silent past run.stall_s is named, then restarted.
        self._collector_calls, self._shard_calls = Calls(a.num_collectors), Calls(r.num_shards)
        self.stalls = StallWatch(config.run.stall_s, self._restart_stalled)

    def turn(self) -> None:
        """A tick's wait, then the actors looked after: a restarted collector's loop, the replay's snapshots."""
        time.sleep(TICK_S)
        self.check_loops()
        self.snapshot_if_due()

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
        assert isinstance(self.learner, ActorLearner), "only a learner actor restarts"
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
        """Its loop's call failed: the death is counted (CollectorRecord.died),
        and the process Ray restarts continues the old one's counters (and so
        its schedule)."""
        record = self.records[i]
        record.died(
            actor_restarts(process_of(self.collectors[i])),
            self.config.actors.chunk_size,
            time.monotonic(),
            _last_line(error.error_msg),
        )
        old = record.stats
        self._start_collector(i, {"env_steps": old["env_steps"], "episodes": old["episodes"], "rng": ""})
        self.locations.again(("collector", i))  # Ray may have restarted it on another node

    def snapshot_if_due(self) -> None:
        """Every run.snapshot_period_s, each shard writes its snapshot (one round at a time)."""
        if not self._snapshots.due():
            return
        pending = (
            ray.wait(self._snapshot_calls, num_returns=len(self._snapshot_calls), timeout=0)[1]
            if self._snapshot_calls
            else []
        )
        if pending:
            return  # the previous round is still writing
        errors = []
        for j, ref in enumerate(self._snapshot_calls):
            try:
                ray.get(ref)
            except RayTaskError as e:  # its save() raised (a full disk, a store out of reach)
                errors.append(f"shard {j}: {_last_line(str(e.cause))}")
            except RayActorError:
                pass  # its process died: a restart, counted as one
        self._say_snapshot_errors(errors)
        self._snapshots.done()
        self._snapshot_calls = [shard.save.remote() for shard in self.shards]
        self._snapshot_round_at = time.monotonic()

    def _say_snapshot_errors(self, errors: list[str]) -> None:
        """Keep the latest failures for summary.json; the first one is said on the terminal, once a run."""
        if errors:
            self.snapshot_errors = errors
        if errors and not self._snapshot_failure_said:
            self._snapshot_failure_said = True
            print(
                f"qfleet: warning: a replay snapshot was not written ({errors[0]}); the run goes on, but a shard "
                "restarted now would start empty (summary.json's snapshot_errors keeps the latest)",
                file=sys.stderr,
                flush=True,
            )

    def save(self, snapshots: bool = True) -> tuple[bytes, list[dict]]:
        """Learner state and each collector's progress, with (unless `snapshots` is False) fresh replay
        snapshots, each shard writing its own; deploy/job/run.py writes the checkpoint."""
        saves = [shard.save.remote() for shard in self.shards] if snapshots else []
        learner_state = self.learner.save()
        progress = self._gather([c.progress.remote() for c in self.collectors], self._last_progress)
        self._last_progress = progress
        done = ray.wait(saves, num_returns=len(saves), timeout=STOP_TIMEOUT_S / 2)[0] if saves else []
        errors = []
        for j, ref in enumerate(saves):
            if ref not in done:
                errors.append(f"shard {j}: snapshot not written in time")
                continue
            try:
                ray.get(ref)
            except (RayActorError, RayTaskError) as e:
                errors.append(f"shard {j}: {_last_line(str(e))}")
        self.snapshot_errors = errors  # what this checkpoint's round found (none: all written)
        self._say_snapshot_errors(errors)
        return learner_state, progress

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
        last = [record.stats for record in self.records]
        answers = self._collector_calls.gather(self.collectors, "stats", last, POLL_TIMEOUT_S)
        # An answer that is the previous stats is no answer (a process restarting).
        collectors = [
            record.accept(None if new is old else new) for record, old, new in zip(self.records, last, answers)
        ]
        shards = self._poll_shards()
        stalled = self.stalls.check(self._silences(answers, last))
        learner = self.learner.stats()
        self.locations.collect()
        evals = self._eval_results()
        restarts = {
            "actors/restarts": sum(record.restarts for record in self.records),
            "replay/restarts": sum(self.shard_restarts),
            **({"learner/restarts": self.learner.restarts} if isinstance(self.learner, ActorLearner) else {}),
        }
        counters = Counters.of(collectors, shards, learner, restarts)
        counters.stalled = stalled
        return counters, evals

    def _silences(self, answers: list[dict], last: list[dict]) -> dict[str, tuple[float, str]]:
        """Each component's seconds without progress, and what it is stuck in:
        an unanswered stats call, or (a collector answers from its second
        thread) an env inside one step() for that long."""
        now = time.monotonic()
        out = {}
        for i, (new, old) in enumerate(zip(answers, last)):
            silent, busy = self._collector_calls.silent_s(i, now), 0.0 if new is old else new.get("env_busy_s", 0.0)
            out[f"collector {i}"] = (
                (silent, "has not answered") if silent >= busy else (busy, "has been inside its env's step()")
            )
        # A shard answers one call at a time: one writing its snapshot is busy, not hung, for up to
        # run.stall_s of that write (a stopped shard's save never ends: it must not hide it for longer).
        calls = self._snapshot_calls
        saving = set(ray.wait(calls, num_returns=len(calls), timeout=0)[1]) if calls else set()
        writing = now - self._snapshot_round_at < self.config.run.stall_s
        for j in range(len(self.shards)):
            busy = writing and j < len(calls) and calls[j] in saving
            out[f"shard {j}"] = (0.0 if busy else self._shard_calls.silent_s(j, now), "has not answered")
        return out

    def _restart_stalled(self, name: str) -> None:
        """Kill a stalled component's process (a SIGSTOPped one too); Ray starts it again, as after a crash."""
        kind, index = name.split()
        actors, calls = (
            (self.collectors, self._collector_calls) if kind == "collector" else (self.shards, self._shard_calls)
        )
        print(
            f"qfleet: {name} stalled past {STALL_LIMIT * self.config.run.stall_s:g} s: restarting it",
            file=sys.stderr,
            flush=True,
        )
        ray.kill(cast(ActorHandle, process_of(actors[int(index)])), no_restart=False)
        calls.forget(int(index))

    def _eval_results(self) -> list[dict]:
        """Collector 0's evaluations since the last answer. An unanswered call
        stays pending for the next tick: its answer drains the results."""
        assert self._eval_call is not None, "poll() asks before it reads"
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
        shards = self._shard_calls.gather(self.shards, "stats", self.last_shard_stats, POLL_TIMEOUT_S)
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
        for record, actor in zip(self.records, self.collectors):
            record.restarts = max(record.restarts, actor_restarts(process_of(actor)) or 0)
        for j, actor in enumerate(self.shards):
            self.shard_restarts[j] = max(self.shard_restarts[j], actor_restarts(actor) or 0)
        self.locations.collect(timeout_s=POLL_TIMEOUT_S / 2)
        if isinstance(self.learner, ActorLearner):
            learner = {"host": "actor", **self.locations.of(("learner", 0)), **self.learner.report()}
        else:
            learner = {"host": "driver", **{k: v for k, v in driver_whereabouts().items() if k != "pid"}}
        everywhere = list(range(len(self.shards)))
        return run.report(
            [
                run.collector_entry(
                    record.stats,
                    self.plan.home_shards(i) or everywhere,
                    record.restarts,
                    self.locations.of(("collector", i)),
                )
                for i, record in enumerate(self.records)
            ],
            [
                run.shard_entry(j, s, self.shard_restarts[j], self.locations.of(("shard", j)))
                for j, s in enumerate(self.last_shard_stats)
            ],
            learner,
            self.plan.describe(),
            moved=self.locations.moves,
            snapshot_errors=self.snapshot_errors,
            stalls=self.stalls.log,
        )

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
        _kill_all([*self.collectors, *self.shards])
