"""Collection over Ray against a bare loop, Ray transport cost, and scaling.

    python tests/bench/collection_bench.py [--seconds 8]

qfleet: Collector actors of the default config (CartPole-v1, 16 copies each:
inference, per-copy epsilon-greedy, n-step, chunked inserts) feeding live
WireShard actors over Ray; no learner and no rate limiter, so nothing but
collection sets the pace. Bare: the same vector env and the same NumPy
forward pass (argmax actions) in this process, no Ray, no replay; it runs
before and after the Ray part and the ratio uses their mean.

Per-step cost: the CPU per env step of the same Collector run in this
process with no sink (collect() only). Transport cost, CPU microseconds per
transition, measured directly (a difference of two noisy collector runs is
noise): this process hands pre-built chunks of the default size to
RayBatchSink, as a collector does, and its CPU (Ray's threads included) plus
the shards' CPU per item, less what the same inserts cost a shard in process
(its own work, not transport), is the cost. The share of a step is taken
per repeat (transport to one shard measured right after the per-step cost)
and its median reported; the table for 1, 2 and 4 shards is measured at the end.
Scaling: 1, 2 and 4 collectors into one shard, and one collector into 1, 2
and 4 shards (on 2 cores, more processes share the same two).
Results go to docs/bench-results/collection.json.
"""

from __future__ import annotations

import os

# Before NumPy loads: one BLAS thread, as every Ray worker of the job has
# (deploy/launch.py), so the bare loop gets no second core the collector lacks.
for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_name] = "1"

import dataclasses
import statistics
import time

import numpy as np
import psutil
import ray
import torch

from actors.collector import Collector
from common import wire
from common.envs import make_vec
from common.qnet import NumpyQNetwork
from common.torch_qnet import QNetwork, weights_of
from common_bench import default_job, random_chunk, save
from deploy.components import seed_of
from deploy.launch import ray_session
from deploy.ray_clients import RayBatchSink
from replay.shard import ReplayShard
from replay.wire_shard import WireShard

WARMUP_S = 3.0
REPEATS = 3
SCALING = ((2, 1), (4, 1), (1, 2), (1, 4))  # (collectors, shards) besides the default (1, 1)


def bare_steps_per_s(config, spec, arrays, seconds: float) -> float:
    net = NumpyQNetwork(spec, arrays)
    env = make_vec(config.env.id, config.actors.envs_per_collector, config.env.kwargs)
    obs, _ = env.reset(seed=0)
    resetting = np.zeros(env.num_envs, dtype=bool)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        obs, _, terminated, truncated, _ = env.step(net(np.asarray(obs, dtype=np.float32)).argmax(axis=1))
        steps += env.num_envs - int(resetting.sum())  # autoreset steps are not env steps (as the collector counts)
        resetting = terminated | truncated
    return steps / (time.perf_counter() - start)


def inprocess_cpu_us_per_step(config, spec, arrays, seconds: float) -> float:
    collector = Collector(config.env, config.actors, spec, 0, seed_of(config, "collector", 0))
    collector.set_weights(wire.encode_weights(0, arrays))
    collector.collect()
    steps, cpu, start = collector.env_steps, time.process_time(), time.perf_counter()
    while time.perf_counter() - start < seconds:
        collector.collect()
    return 1e6 * (time.process_time() - cpu) / (collector.env_steps - steps)


def store_cpu_us_per_item(replay_config, obs_shape, chunk: int) -> float:
    """What an insert costs a shard in process: its own work, not transport."""
    shard = ReplayShard(dataclasses.replace(replay_config, samples_per_insert=0.0), obs_shape, 0)  # store every chunk
    rng = np.random.default_rng(1)
    chunks = [random_chunk(rng, chunk, obs_shape) for _ in range(max(20, 400_000 // chunk))]
    start = time.process_time()
    for b in chunks:
        shard.insert(b)
    return 1e6 * (time.process_time() - start) / (len(chunks) * chunk)


def transport_cpu_us(config, info, shards: int, store_us: float, chunks: int = 150) -> dict:
    """Ray's cost of moving transitions, measured directly: this process hands
    pre-built chunks of the default size to RayBatchSink (encode, submit,
    settle: a collector's side, Ray's threads included) and the shards' CPU
    per item is taken less their in-process store cost."""
    r = dataclasses.replace(config.replay, num_shards=shards, samples_per_insert=0.0)
    actors = [ray.remote(WireShard).options(num_cpus=1.0 / shards, enable_task_events=False).remote(r, info.obs_shape, j) for j in range(shards)]
    pids = [s["pid"] for s in ray.get([a.stats.remote() for a in actors])]
    rng = np.random.default_rng(2)
    batches = [random_chunk(rng, config.actors.chunk_size, info.obs_shape) for _ in range(8)]
    sink = RayBatchSink(actors, config.actors.max_inflight_inserts)
    for b in batches:  # warm-up
        sink.insert(b)
    sink.flush()
    caller, served = time.process_time(), [cpu_s(p) for p in pids]
    for i in range(chunks):
        sink.insert(batches[i % len(batches)])
    sink.flush()
    items = chunks * config.actors.chunk_size
    caller_us = 1e6 * (time.process_time() - caller) / items
    shard_us = 1e6 * sum(cpu_s(p) - c for p, c in zip(pids, served)) / items - store_us
    for a in actors:
        ray.kill(a)
    return {"shards": shards, "sender_us": round(caller_us, 3), "shard_us": round(shard_us, 3), "total_us": round(caller_us + shard_us, 3)}


def cpu_s(pid: int) -> float:
    t = psutil.Process(pid).cpu_times()
    return t.user + t.system


def ray_collection(config, info, spec, arrays, collectors: int, shards: int, seconds: float) -> dict:
    a = dataclasses.replace(config.actors, num_collectors=collectors)
    r = dataclasses.replace(config.replay, num_shards=shards, samples_per_insert=0.0)
    share = 1.0 / (collectors + shards)
    quiet = {"enable_task_events": False}
    shard_actors = [ray.remote(WireShard).options(num_cpus=share, **quiet).remote(r, info.obs_shape, j) for j in range(shards)]
    actors = [
        ray.remote(Collector).options(num_cpus=share, max_concurrency=2, **quiet).remote(config.env, a, spec, i, seed_of(config, "collector", i))
        for i in range(collectors)
    ]
    payload = wire.encode_weights(0, arrays)
    ray.get([c.set_weights.remote(payload) for c in actors])
    loops = [c.run.remote(RayBatchSink(shard_actors, a.max_inflight_inserts, first_shard=i)) for i, c in enumerate(actors)]
    time.sleep(WARMUP_S)

    def sample() -> tuple[list[dict], list[dict], list[float], list[float]]:
        cs, ss = ray.get([c.stats.remote() for c in actors]), ray.get([s.stats.remote() for s in shard_actors])
        return cs, ss, [cpu_s(c["pid"]) for c in cs], [cpu_s(s["pid"]) for s in ss]

    c0, s0, ccpu0, scpu0 = sample()
    time.sleep(seconds)
    c1, s1, ccpu1, scpu1 = sample()
    for c in actors:
        c.stop.remote()
    ray.get(loops)
    for actor in [*actors, *shard_actors]:
        ray.kill(actor)
    wall = c1[0]["time"] - c0[0]["time"]
    steps = sum(b["env_steps"] - a["env_steps"] for a, b in zip(c0, c1))
    inserted = sum(b["inserted"] - a["inserted"] for a, b in zip(s0, s1))
    return {
        "collectors": collectors, "shards": shards,
        "env_steps_per_s": round(steps / wall, 1),
        # per env step, Ray's threads included
        "collector_cpu_us_per_step": round(1e6 * (sum(ccpu1) - sum(ccpu0)) / steps, 3),
        "shard_cpu_us_per_item": round(1e6 * (sum(scpu1) - sum(scpu0)) / inserted, 3),
    }


def main() -> None:
    seconds, config, info, spec = default_job(8.0)
    torch.manual_seed(0)
    arrays = weights_of(QNetwork(spec))
    store_us = store_cpu_us_per_item(config.replay, info.obs_shape, config.actors.chunk_size)
    # The default topology REPEATS times, each between two bare runs (this
    # machine drifts by tens of percent over minutes); the medians are reported.
    # The transport share is a ratio of two CPU costs: each repeat measures
    # both back to back, so a slow minute moves numerator and denominator alike.
    bares, steps_us, defaults, shares = [bare_steps_per_s(config, spec, arrays, seconds)], [], [], []
    with ray_session(None):
        for _ in range(REPEATS):
            steps_us.append(inprocess_cpu_us_per_step(config, spec, arrays, seconds))
            shares.append(transport_cpu_us(config, info, 1, store_us)["total_us"] / steps_us[-1])
            defaults.append(ray_collection(config, info, spec, arrays, 1, 1, seconds))
            bares.append(bare_steps_per_s(config, spec, arrays, seconds))
            print(defaults[-1], f"transport share {100 * shares[-1]:.1f}%", flush=True)
        scaling = [ray_collection(config, info, spec, arrays, c, s, seconds) for c, s in SCALING]
        transport = [transport_cpu_us(config, info, shards, store_us) for shards in (1, 2, 4)]
    ratios = [d["env_steps_per_s"] / ((before + after) / 2) for d, before, after in zip(defaults, bares, bares[1:])]
    default = sorted(defaults, key=lambda d: d["env_steps_per_s"])[REPEATS // 2]
    result = {
        "envs_per_collector": config.actors.envs_per_collector, "chunk_size": config.actors.chunk_size,
        "network": list(spec.hidden),
        "bare_env_steps_per_s": [round(b, 1) for b in bares],
        "qfleet_env_steps_per_s": [d["env_steps_per_s"] for d in defaults],
        "collection_ratios": [round(r, 3) for r in ratios],
        "collection_ratio": round(statistics.median(ratios), 3),
        "shard_store_cpu_us_per_item": round(store_us, 3),
        "inprocess_collector_cpu_us_per_step": [round(u, 3) for u in steps_us],
        "transport": transport,
        "transport_shares": [round(v, 4) for v in shares],
        "transport_share_of_step": round(statistics.median(shares), 4),
        "default": default,
        "scaling": [default, *scaling],
    }
    path = save("collection", result)
    print(f"collection ratios {result['collection_ratios']} (median {result['collection_ratio']}); "
          f"transport {100 * result['transport_share_of_step']:.1f}% of a step (median of {[f'{100 * v:.1f}%' for v in shares]}) -> {path}")


if __name__ == "__main__":
    main()
