"""The Ray job: the one place that turns components into Ray actors.

Topology: `num_shards` WireShard actors, `num_collectors` Collector actors,
one Learner, one Evaluator. The driver (this process) starts them, publishes
version 0, starts their loops, then every tick reads their counters, reports
progress, and stops everything at the budget or when the greedy evaluation
reaches the target.

CPU shares: the learner gets one CPU (or a GPU); everything else shares one
more, so the default job fits 2 cores. Collectors and the learner are
threaded actors (max_concurrency=2): their loop runs in one thread while
set_weights / stats / stop arrive on the other.
"""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import ray

from actors.collector import Collector
from actors.evaluator import Evaluator
from common.config import Config
from deploy.components import env_info, exact_model_of, net_spec, seed_of
from deploy.monitor import Counters, RunMonitor
from deploy.signals import graceful_stop
from deploy.ray_clients import RayBatchSink, RayBatchSource, RayWeightsPublisher
from replay.wire_shard import WireShard

TICK_S = 0.25
STOP_TIMEOUT_S = 10.0
# Worker processes use one BLAS/OpenMP thread each: 2 cores, many processes.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class InsecureRayError(RuntimeError):
    """Asked to run Ray with token authentication turned off."""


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
        ray.init(address=address, runtime_env={"env_vars": WORKER_ENV}, logging_level="WARNING")
    else:
        # Workers inherit this environment from the raylet we start: cheaper
        # than a runtime_env, which keeps Ray from using its prestarted workers.
        for name, value in WORKER_ENV.items():
            os.environ.setdefault(name, value)
        ray.init(
            num_cpus=max(2, os.cpu_count() or 2),
            include_dashboard=False,  # and the dashboard's server would bind 127.0.0.1 only
            dashboard_host="127.0.0.1",
            object_store_memory=256 * 1024**2,
            logging_level="WARNING",
        )
    try:
        yield
    finally:
        ray.shutdown()


class LearnerActor:
    """The Learner as a Ray actor. torch is imported in the actor's process
    only: the driver never loads it (about 220 MB and 1.5 s saved)."""

    def __init__(self, *args, **kwargs):
        from learner.learner import Learner

        self._learner = Learner(*args, **kwargs)

    def run(self) -> dict:
        return self._learner.run()

    def stop(self) -> None:
        self._learner.stop()

    def stats(self) -> dict:
        return self._learner.stats()

    def publish(self) -> None:
        self._learner.publish()


class Topology:
    """The actors of one job, created from their own config sections."""

    def __init__(self, config: Config):
        info = env_info(config)
        spec = net_spec(config, info)
        a, r, l = config.actors, config.replay, config.learner
        # Everything but the learner shares one CPU.
        share = 1.0 / (a.num_collectors + r.num_shards + 1)
        self.shards = [
            ray.remote(WireShard).options(num_cpus=share, name=f"qfleet-shard-{j}").remote(r, info.obs_shape, seed_of(config, "shard", j))
            for j in range(r.num_shards)
        ]
        collector_names = [f"qfleet-collector-{i}" for i in range(a.num_collectors)]
        # The learner first: its start (importing torch) is the slowest.
        source = RayBatchSource(self.shards, l.batch_size, l.batches_per_call, r.beta, l.prefetch, seed_of(config, "sampler"))
        publisher = RayWeightsPublisher([*collector_names, "qfleet-evaluator"])
        gpus = 1 if l.device == "cuda" else 0
        self.learner = (
            ray.remote(LearnerActor)
            .options(num_cpus=1, num_gpus=gpus, max_concurrency=2, name="qfleet-learner")
            .remote(l, spec, source, publisher, seed_of(config, "learner"))
        )
        self.collectors = [
            ray.remote(Collector)
            .options(num_cpus=share, max_concurrency=2, name=name)
            .remote(config.env, a, spec, i, seed_of(config, "collector", i))
            for i, name in enumerate(collector_names)
        ]
        self.evaluator = (
            ray.remote(Evaluator)
            .options(num_cpus=share, max_concurrency=2, name="qfleet-evaluator")
            .remote(
                config.env, spec, config.run.eval_episodes, config.run.eval_epsilon, seed_of(config, "evaluator"),
                config.run.eval_period_s, exact_model_of(config),
            )
        )
        self.sinks = [RayBatchSink(self.shards, a.max_inflight_inserts, first_shard=i) for i in range(a.num_collectors)]
        self.loops: dict = {}  # run() ref -> which loop

    def start(self) -> None:
        ray.get(self.learner.publish.remote())  # version 0 before anyone collects
        for i, (collector, sink) in enumerate(zip(self.collectors, self.sinks)):
            self.loops[collector.run.remote(sink)] = f"collector {i}"
        self.loops[self.learner.run.remote()] = "learner"
        self.loops[self.evaluator.run.remote()] = "evaluator"

    def check_loops(self) -> None:
        """Raise the error of any loop that ended before it was told to stop."""
        done, _ = ray.wait(list(self.loops), num_returns=len(self.loops), timeout=0)
        for ref in done:
            ray.get(ref)  # raises the actor's error
            raise RuntimeError(f"the {self.loops[ref]} loop ended early")

    def poll(self) -> tuple[Counters, list[dict]]:
        collectors = ray.get([c.stats.remote() for c in self.collectors])
        learner = ray.get(self.learner.stats.remote())
        shards = ray.get([s.stats.remote() for s in self.shards])
        evals = ray.get(self.evaluator.results.remote())
        versions = [c["policy_version"] for c in collectors]
        counters = Counters(
            env_steps=sum(c["env_steps"] for c in collectors),
            updates=learner["updates"],
            replay_size=sum(s["size"] for s in shards),
            policy_lag=learner["updates"] - min(versions),
            scalars={
                **{k: v for k, v in learner.items() if k.startswith(("losses/", "timers/"))},
                "actors/episodes": sum(c["episodes"] for c in collectors),
                "replay/refused_inserts": sum(s["refused_inserts"] for s in shards),
                "replay/refused_samples": sum(s["refused_samples"] for s in shards),
            },
        )
        returns = [c["mean_return"] for c in collectors if c["mean_return"] is not None]
        if returns:
            counters.scalars["charts/episodic_return"] = sum(returns) / len(returns)
        self.last_collector_stats = collectors
        return counters, evals

    def stop(self) -> None:
        """Ask every loop to end and wait for them (bounded).

        Collectors first: while the learner still samples, the rate limiter
        takes their last chunks, so none is left waiting on a refused insert.
        """
        for collectors_first in (True, False):
            actors = self.collectors if collectors_first else [self.learner, self.evaluator]
            for actor in actors:
                actor.stop.remote()
            loops = [ref for ref, name in self.loops.items() if name.startswith("collector") == collectors_first]
            ray.wait(loops, num_returns=len(loops), timeout=STOP_TIMEOUT_S / 2)

    def kill(self) -> None:
        for actor in [*self.collectors, self.learner, self.evaluator, *self.shards]:
            ray.kill(actor)


def run_ray(config: Config, out_dir: Path, start_time: float, address: str | None = None) -> dict:
    with ray_session(address), graceful_stop() as interrupted:
        monitor = RunMonitor(config, out_dir, start_time)
        topology = Topology(config)
        try:
            topology.start()
            while monitor.should_stop(interrupted.is_set()) is None:
                time.sleep(TICK_S)
                topology.check_loops()
                counters, evals = topology.poll()
                monitor.counters = counters
                for result in evals:
                    monitor.on_eval(result)
                monitor.tick(counters)
            topology.stop()
        finally:
            # Named actors outlive a job in a shared Ray (a test session, a cluster).
            topology.kill()
        monitor.extra["collectors"] = [
            {k: c[k] for k in ("index", "env_steps", "policy_version", "weight_updates", "epsilon")}
            for c in topology.last_collector_stats
        ]
        return monitor.finish()
