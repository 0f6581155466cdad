"""The job on the 3-node local cluster (deploy/local-cluster.sh) against the
embedded default, in one run on this machine: env steps/s and learner
updates/s with 1, 2 and 4 collectors, and what crossing nodes costs a
transition. Writes docs/bench-results/cluster.json; docs/scaling.md derives
"how many collectors and shards one learner can feed" from it.

    .venv/bin/python tests/bench/cluster_bench.py [--seconds 20]

Not run by make test or make bench (it starts its own cluster: a few minutes).
Two cores cap every figure here: a collector, a shard and the learner share
them whatever the layout, so the job rates say what the layout costs, not
what a cluster of many machines gains. The transport probe measures the CPU
per transition of an insert from a sender on the shard's node and on another
node (another raylet, over TCP) alike, in alternating rounds.

Inside the cluster (`inside OUT.json`, the job the script submits) it runs
the jobs with the learner as an actor, as on any cluster.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repo, also inside the cluster's job

from tests.bench.common_bench import DEFAULT_CONFIG, REPO, RESULTS, random_chunk, run_job  # noqa: E402

OUT = RESULTS / "cluster.json"
COLLECTORS = (1, 2, 4)
CHUNKS = 24  # per probe round, of actors.chunk_size transitions
ROUNDS = 4


def job_rates(summary: dict, collectors: int) -> dict:
    return {
        "collectors": collectors,
        "env_steps_per_s": round(summary["env_steps_per_s"], 1),
        "updates_per_s": round(summary["updates_per_s"], 1),
        "wall_s": round(summary["wall_s"], 1),
        "learner_host": summary["learner"]["host"],
        "collector_nodes": sorted({c["node_ip"] for c in summary["collectors"]}),
        "shard_nodes": [s["node_ip"] for s in summary["shards"]],
        "learner_node": summary["learner"]["node_ip"],
        "peak_rss_mb": round(summary["peak_rss_mb"], 1),
        # This machine's 1-minute load at the end: above ~3 on 2 cores, something else was running too.
        "load_1min": round(os.getloadavg()[0], 2),
    }


def job_overrides(seconds: float, collectors: int) -> list[str]:
    """The default job, trained on for `seconds` whatever it reaches, so the rates are over the same time."""
    return [f"run.max_wall_s={seconds}", "run.stop_on_target=false", f"actors.num_collectors={collectors}"]


# On the cluster, the Ape-X layout: collectors and 2 shards (one per worker node) on the worker nodes, half
# a CPU each so 4 collectors fit their 4 logical CPUs, and the learner on the head node.
CLUSTER_OVERRIDES = [
    "replay.num_shards=2",
    "placement.collector_num_cpus=0.5",
    "placement.shard_num_cpus=0.5",
    "placement.collector_resources={collector_node = 1}",
    "placement.learner_resources={head_node = 1}",
]


def embedded(seconds: float) -> list[dict]:
    """The embedded default (one collector, one shard, the learner in the driver), as `qfleet train` runs it."""
    rows = []
    for n in COLLECTORS:
        with tempfile.TemporaryDirectory() as tmp:
            summary, _ = run_job(Path(tmp) / "run", job_overrides(seconds, n))
            rows.append(job_rates(summary, n))
        print(
            f"embedded, {n} collector(s): {rows[-1]['env_steps_per_s']:,.0f} steps/s, {rows[-1]['updates_per_s']:.0f} updates/s",
            file=sys.stderr,
        )
    return rows


def on_cluster(seconds: float) -> dict:
    """Start the local cluster and run `inside` as its job."""
    with tempfile.TemporaryDirectory() as tmp:
        env = {
            **os.environ,
            "QFLEET_CLUSTER_ENTRYPOINT": f"python tests/bench/cluster_bench.py inside {tmp}/inside.json --seconds {seconds}",
        }
        subprocess.run(["bash", "deploy/local-cluster.sh"], cwd=REPO, env=env, check=True)
        return json.loads(Path(f"{tmp}/inside.json").read_text())


def inside(out: str, seconds: float) -> None:
    import ray

    from common.config import load
    from deploy.job.ray.launch import run_ray
    from deploy.job.ray.ray_session import WORKER_ENV

    # Read before ray.init: joining re-creates the job's runtime env, its working dir included, and files
    # read meanwhile may be missing for a moment.
    configs = {n: load(DEFAULT_CONFIG, [*job_overrides(seconds, n), *CLUSTER_OVERRIDES]) for n in COLLECTORS}
    probe_config = load(DEFAULT_CONFIG)
    # One connection for every job (run_ray uses one that is open): a second ray.init in a job's driver fails.
    ray.init(address=os.environ["RAY_ADDRESS"], runtime_env={"env_vars": WORKER_ENV}, logging_level="WARNING")
    rows = []
    try:
        for n, config in configs.items():
            with tempfile.TemporaryDirectory() as tmp:
                rows.append(job_rates(run_ray(config, Path(tmp), time.time(), learner_in_driver=False), n))
            print(f"cluster, {n} collector(s): {rows[-1]}", file=sys.stderr)
        probe = transport_probe(probe_config)
    finally:
        ray.shutdown()
    Path(out).write_text(json.dumps({"jobs": rows, "transport": probe}))


def transport_probe(config) -> dict:
    """CPU per transition of inserting default-size chunks into a shard on
    worker node A, from a sender on A and from one on node B, rounds
    alternating; each side's CPU is read in its own process, less what the
    shard's store costs in process (its own work, not transport)."""
    import dataclasses

    import numpy as np
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    from common.specs import env_info
    from replay.wire_shard import WireShard

    info = env_info(config)
    r = dataclasses.replace(config.replay, num_shards=1, samples_per_insert=0.0)
    a, b = worker_nodes()[:2]
    on = lambda node: NodeAffinitySchedulingStrategy(node["NodeID"], soft=False)  # noqa: E731
    shard = (
        ray.remote(WireShard)
        .options(num_cpus=0.5, scheduling_strategy=on(a))
        .remote(r, info.obs, 0, num_actions=info.num_actions)
    )
    shard_pid = ray.get(shard.stats.remote())["pid"]

    @ray.remote(num_cpus=0.5)
    class Sender:
        def __init__(self, chunk: int):
            from common import wire

            rng = np.random.default_rng(0)
            self.payloads = [wire.encode_batch(random_chunk(rng, chunk, info.obs_shape)) for _ in range(4)]
            self.chunk = chunk

        def send(self, target, count: int) -> float:
            """CPU seconds of this process for `count` inserts, one call in flight at a time."""
            start = time.process_time()
            for i in range(count):
                ray.get(target.insert.remote(self.payloads[i % len(self.payloads)], self.chunk))
            return time.process_time() - start

    chunk = config.actors.chunk_size
    senders = {
        "same_node": Sender.options(scheduling_strategy=on(a)).remote(chunk),
        "cross_node": Sender.options(scheduling_strategy=on(b)).remote(chunk),
    }
    for s in senders.values():
        ray.get(s.send.remote(shard, 4))  # warm: connections, the first copies
    totals = alternating_rounds(senders, shard, shard_pid)
    out, store_us = in_process_store(r, info, chunk)
    items = ROUNDS * CHUNKS * chunk
    for key, t in totals.items():
        out[key] = per_transition(t, items, store_us)
    for actor in (shard, *senders.values()):
        ray.kill(actor)
    return out


def worker_nodes() -> list[dict]:
    """The cluster's live nodes that run collectors, by address."""
    import ray

    return sorted(
        (n for n in ray.nodes() if n["Alive"] and n["Resources"].get("collector_node")),
        key=lambda n: n["NodeManagerAddress"],
    )


def alternating_rounds(senders: dict, shard, shard_pid: int) -> dict:
    """ROUNDS rounds, each sender in turn sending CHUNKS inserts to the shard: per sender, the CPU seconds
    of its process and of the shard's, and the wall seconds."""
    import psutil
    import ray

    cpu = lambda pid: sum(psutil.Process(pid).cpu_times()[:2])  # noqa: E731 - every node is this machine
    totals = {k: {"send_s": 0.0, "shard_s": 0.0, "wall_s": 0.0} for k in senders}
    for _ in range(ROUNDS):
        for key, sender in senders.items():
            s0, t0 = cpu(shard_pid), time.perf_counter()
            totals[key]["send_s"] += ray.get(sender.send.remote(shard, CHUNKS))
            totals[key]["wall_s"] += time.perf_counter() - t0
            totals[key]["shard_s"] += cpu(shard_pid) - s0
    return totals


def in_process_store(r, info, chunk: int) -> tuple[dict, float]:
    """What the probe's inserts cost a shard in this process (its store's own work, not transport), and
    a chunk's bytes on the wire per transition: (the figures as reported, the store's us per transition)."""
    import numpy as np

    from common import wire
    from replay.shard import ReplayShard

    local = ReplayShard(r, info.obs, 0, num_actions=info.num_actions)
    rng = np.random.default_rng(1)
    batches = [random_chunk(rng, chunk, info.obs_shape) for _ in range(4)]
    start = time.process_time()
    for i in range(ROUNDS * CHUNKS):
        local.insert(batches[i % 4])
    store_us = 1e6 * (time.process_time() - start) / (ROUNDS * CHUNKS * chunk)
    out = {
        "chunk": chunk,
        "bytes_per_transition": round(len(wire.encode_batch(batches[0])) / chunk, 1),
        "store_us": round(store_us, 3),
    }
    return out, store_us


def per_transition(t: dict, items: int, store_us: float) -> dict:
    """One sender's totals (CPU of sender and shard, wall time) per transition, the store's own cost taken off."""
    return {
        "sender_us": round(1e6 * t["send_s"] / items, 3),
        "shard_us": round(1e6 * t["shard_s"] / items - store_us, 3),
        "transport_us": round(1e6 * (t["send_s"] + t["shard_s"]) / items - store_us, 3),
        "transitions_per_s": round(items / t["wall_s"], 1),
    }


def machine() -> dict:
    import platform

    import psutil
    import ray

    return {
        "date": time.strftime("%Y-%m-%d"),
        "cores": psutil.cpu_count(),
        "memory_gb": round(psutil.virtual_memory().total / 2**30, 1),
        "python": platform.python_version(),
        "ray": ray.__version__,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", nargs="?", default="all", choices=["all", "inside"])
    parser.add_argument("out", nargs="?", default=str(OUT))
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args()
    if args.mode == "inside":
        inside(args.out, args.seconds)
        return
    started = time.time()
    results = {"machine": machine(), "seconds_per_job": args.seconds, "cluster_overrides": CLUSTER_OVERRIDES}
    results["embedded"] = embedded(args.seconds)
    results.update(on_cluster(args.seconds))
    results["bench_wall_s"] = round(time.time() - started, 1)
    Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
