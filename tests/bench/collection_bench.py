"""Collection over Ray against a bare loop, Ray transport cost, and scaling.

    python tests/bench/collection_bench.py [--seconds 8]

(--seconds: the length of each scaling run; the two ratios use fixed slices.)

qfleet: Collector actors of the default config (CartPole-v1, 16 copies each:
inference, per-copy epsilon-greedy, n-step, chunked inserts) feeding live
WireShard actors over Ray; no learner and no rate limiter, so nothing but
collection sets the pace. Bare: the same vector env and the same NumPy
forward pass (argmax actions) in this process, no Ray, no replay. The two
alternate in slices of 1.5 s (collection_ratio), the collector's loop
stopped while the bare loop runs; the ratio of their pooled rates is one
repeat's, and the median of the repeats is reported.

Transport's share of a step: the CPU per env step of the same Collector in
this process with no sink (collect() only), against Ray's cost per
transition, measured directly (a difference of two noisy collector runs is
noise): this process hands pre-built chunks of the default size to
the sharded sink (ShardedSink over RayTransport), as a collector does, and its CPU (Ray's threads included) plus
the shard's CPU, less what the same inserts cost a shard in process (its own
work, not transport), is the cost. The two alternate in short slices
(transport_share), once per repeat; the median share is reported. A table
of the transport cost with 1, 2 and 4 shards is measured at the end.
Scaling: 1, 2 and 4 collectors into one shard, and one collector into 1, 2
and 4 shards (on 2 cores, more processes share the same two).
Results go to docs/bench-results/collection.json.
"""

from __future__ import annotations

import os

# Before NumPy loads: one BLAS thread, as every Ray worker of the job has
# (deploy/job/ray/launch.py), so the bare loop gets no second core the collector lacks.
for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_name] = "1"

import dataclasses
import statistics
import time

import numpy as np
import psutil
import ray
import torch
from common_bench import default_job, random_chunk, save

from actors.collector import Collector
from common import wire
from common.envs import make_vec
from common.nets import make_inference
from common.nets.torch_module import QNetwork, weights_of
from common.spaces import obs_spec_of
from deploy.job.components import seed_of
from deploy.job.ray.ray_clients import RayTransport
from deploy.job.ray.ray_session import ray_session
from replay.client import ShardedSink
from replay.shard import ReplayShard
from replay.wire_shard import WireShard

WARMUP_S = 3.0
SLICE_WARMUP_S = 0.5
REPEATS = 3
SCALING = ((2, 1), (4, 1), (1, 2), (1, 4))  # (collectors, shards) besides the default (1, 1)


def bare_steps_per_s(config, spec, arrays, seconds: float) -> float:
    """The same vector env and the same forward pass (NumPy for an MLP, one
    torch thread for a conv net), argmax actions: for images the frames are
    stacked as the network needs them (np ops), nothing stored."""
    net = make_inference(spec, arrays)
    env = make_vec(config.env, config.actors.envs_per_collector)
    obs_spec = obs_spec_of(env.single_observation_space, config.env.frame_stack, config.env.image_layout, config.env.id)
    raw, _ = env.reset(seed=0)
    if obs_spec.is_image:
        stacks = np.zeros((env.num_envs, obs_spec.stack, *obs_spec.frame_shape), obs_spec.dtype)
        stacks[:, -1] = obs_spec.to_frames(raw)
        observe = lambda: stacks.reshape(env.num_envs, *obs_spec.obs_shape)
    else:
        obs = [obs_spec.to_frames(raw)]
        observe = lambda: obs[0]
    resetting = np.zeros(env.num_envs, dtype=bool)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        raw, _, terminated, truncated, _ = env.step(net(observe()).argmax(axis=1))
        if obs_spec.is_image:
            stacks[:, :-1] = stacks[:, 1:]
            stacks[:, -1] = obs_spec.to_frames(raw)
            stacks[resetting, :-1] = 0
        else:
            obs[0] = obs_spec.to_frames(raw)
        steps += env.num_envs - int(resetting.sum())  # autoreset steps are not env steps (as the collector counts)
        resetting = terminated | truncated
    rate = steps / (time.perf_counter() - start)
    env.close()  # ale-py's vector env keeps worker threads until closed
    return rate


QUIET = {"enable_task_events": False}


def remote_shards(config, info, shards: int, num_cpus: float) -> list:
    """`shards` WireShard actors of the default replay config, rate limiter off."""
    r = dataclasses.replace(config.replay, num_shards=shards, samples_per_insert=0.0)
    return [
        ray.remote(WireShard).options(num_cpus=num_cpus, **QUIET).remote(r, info.obs, j, num_actions=info.num_actions)
        for j in range(shards)
    ]


def remote_collectors(config, spec, arrays, collectors: int, num_cpus: float) -> list:
    """`collectors` Collector actors of the default config, each given the weights."""
    a = dataclasses.replace(config.actors, num_collectors=collectors)
    actors = [
        ray.remote(Collector)
        .options(num_cpus=num_cpus, max_concurrency=2, **QUIET)
        .remote(config.env, a, spec, i, seed_of(config, "collector", i), config.replay.compression)
        for i in range(collectors)
    ]
    payload = wire.encode_weights(0, arrays)
    ray.get([c.set_weights.remote(payload) for c in actors])
    return actors


def ray_sink(shard_actors: list, max_inflight: int, first_shard: int = 0) -> ShardedSink:
    """What a collector of a job is handed: the sharded sink over Ray."""
    return ShardedSink(RayTransport(shard_actors), max_inflight, first_shard=first_shard)


def warm_sink(config, info, shard_actors: list) -> tuple[list, ShardedSink]:
    """Pre-built chunks of the default size, and a sink into the shards that
    has already sent each of them once."""
    rng = np.random.default_rng(2)
    batches = [random_chunk(rng, config.actors.chunk_size, info.obs_shape) for _ in range(8)]
    sink = ray_sink(shard_actors, config.actors.max_inflight_inserts)
    insert_chunks(sink, batches, len(batches))
    return batches, sink


def insert_chunks(target, batches: list, count: int) -> None:
    """`count` inserts into a sink or a shard, cycling through `batches`; a sink is flushed."""
    for i in range(count):
        while not target.insert(batches[i % len(batches)]):  # a sink says "not now" while its calls are in flight
            pass
    if isinstance(target, ShardedSink):
        target.flush(60.0)


def collection_ratio(config, info, spec, arrays, rounds: int = 5, slice_s: float = 1.5) -> dict:
    """One collector over Ray into a live shard against the bare loop, in
    alternating slices of `slice_s` (the collector's loop stopped while the
    bare loop runs): this machine's speed drifts within seconds, and slices
    this short see the same drift on both sides. (A stopped collector's last
    one or two inserts may still be arriving at the shard as the bare slice
    starts: about a millisecond of the shard's CPU each.)"""
    [shard] = remote_shards(config, info, 1, num_cpus=0.5)
    [collector] = remote_collectors(config, spec, arrays, 1, num_cpus=0.5)
    sink = ray_sink([shard], config.actors.max_inflight_inserts)
    qfleet_steps = qfleet_s = bare_steps = bare_s = 0.0
    for _ in range(rounds):
        loop = collector.run.remote(sink)
        time.sleep(SLICE_WARMUP_S)  # its first chunk, and the shard's first inserts
        before = ray.get(collector.stats.remote())
        time.sleep(slice_s)
        after = ray.get(collector.stats.remote())
        collector.stop.remote()
        ray.get(loop)
        qfleet_steps += after["env_steps"] - before["env_steps"]
        qfleet_s += after["time"] - before["time"]
        bare_steps += bare_steps_per_s(config, spec, arrays, slice_s) * slice_s
        bare_s += slice_s
    for actor in (collector, shard):
        ray.kill(actor)
    qfleet, bare = qfleet_steps / qfleet_s, bare_steps / bare_s
    return {
        "qfleet_env_steps_per_s": round(qfleet, 1),
        "bare_env_steps_per_s": round(bare, 1),
        "ratio": round(qfleet / bare, 3),
    }


def transport_share(config, info, spec, arrays, rounds: int = 6, step_s: float = 1.0, chunks: int = 48) -> dict:
    """Transport's share of a collector's step, both measured in alternating
    slices: a second of the collector in this process (collect() only, no
    sink), then `chunks` pre-built chunks handed to the sharded sink (ShardedSink over RayTransport) and a live
    shard, then the same chunks stored by a shard in process (its own work,
    not transport). This machine's speed drifts within seconds; slices this
    short move numerator and denominator alike."""
    collector = Collector(config.env, config.actors, spec, 0, seed_of(config, "collector", 0))
    collector.set_weights(wire.encode_weights(0, arrays))
    collector.collect()
    [actor] = remote_shards(config, info, 1, num_cpus=1)
    pid = ray.get(actor.stats.remote())["pid"]
    local = ReplayShard(dataclasses.replace(config.replay, num_shards=1, samples_per_insert=0.0), info.obs_shape, 0)
    batches, sink = warm_sink(config, info, [actor])
    cpu = {"step": 0.0, "send": 0.0, "shard": 0.0, "store": 0.0}
    steps = 0
    for _ in range(rounds):
        first, c0, t0 = collector.env_steps, time.process_time(), time.perf_counter()
        while time.perf_counter() - t0 < step_s:
            collector.collect()
        cpu["step"] += time.process_time() - c0
        steps += collector.env_steps - first
        c0, s0 = time.process_time(), cpu_s(pid)
        insert_chunks(sink, batches, chunks)
        cpu["send"] += time.process_time() - c0
        cpu["shard"] += cpu_s(pid) - s0
        c0 = time.process_time()
        insert_chunks(local, batches, chunks)
        cpu["store"] += time.process_time() - c0
    ray.kill(actor)
    items = rounds * chunks * config.actors.chunk_size
    step_us = 1e6 * cpu["step"] / steps
    transport_us = 1e6 * (cpu["send"] + cpu["shard"] - cpu["store"]) / items
    return {
        "step_us": round(step_us, 3),
        "transport_us": round(transport_us, 3),
        "share": round(transport_us / step_us, 4),
    }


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
    pre-built chunks of the default size to the sharded sink (ShardedSink over RayTransport) (encode, submit,
    settle: a collector's side, Ray's threads included) and the shards' CPU
    per item is taken less their in-process store cost."""
    actors = remote_shards(config, info, shards, num_cpus=1.0 / shards)
    pids = [s["pid"] for s in ray.get([a.stats.remote() for a in actors])]
    batches, sink = warm_sink(config, info, actors)
    caller, served = time.process_time(), [cpu_s(p) for p in pids]
    insert_chunks(sink, batches, chunks)
    items = chunks * config.actors.chunk_size
    caller_us = 1e6 * (time.process_time() - caller) / items
    shard_us = 1e6 * sum(cpu_s(p) - c for p, c in zip(pids, served)) / items - store_us
    for a in actors:
        ray.kill(a)
    return {
        "shards": shards,
        "sender_us": round(caller_us, 3),
        "shard_us": round(shard_us, 3),
        "total_us": round(caller_us + shard_us, 3),
    }


def cpu_s(pid: int) -> float:
    t = psutil.Process(pid).cpu_times()
    return t.user + t.system


def ray_collection(config, info, spec, arrays, collectors: int, shards: int, seconds: float) -> dict:
    share = 1.0 / (collectors + shards)
    shard_actors = remote_shards(config, info, shards, num_cpus=share)
    actors = remote_collectors(config, spec, arrays, collectors, num_cpus=share)
    loops = [
        c.run.remote(ray_sink(shard_actors, config.actors.max_inflight_inserts, first_shard=i))
        for i, c in enumerate(actors)
    ]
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
        "collectors": collectors,
        "shards": shards,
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
    # Both ratios REPEATS times, each from alternating slices (this machine
    # drifts by tens of percent within minutes); the medians are reported.
    with ray_session(None):
        collection, shares = [], []
        for _ in range(REPEATS):
            collection.append(collection_ratio(config, info, spec, arrays))
            shares.append(transport_share(config, info, spec, arrays))
            print(collection[-1], shares[-1], flush=True)
        default = ray_collection(config, info, spec, arrays, 1, 1, seconds)
        scaling = [ray_collection(config, info, spec, arrays, c, s, seconds) for c, s in SCALING]
        transport = [transport_cpu_us(config, info, shards, store_us) for shards in (1, 2, 4)]
    ratios = [c["ratio"] for c in collection]
    result = {
        "envs_per_collector": config.actors.envs_per_collector,
        "chunk_size": config.actors.chunk_size,
        "network": list(spec.hidden),
        "bare_env_steps_per_s": [c["bare_env_steps_per_s"] for c in collection],
        "qfleet_env_steps_per_s": [c["qfleet_env_steps_per_s"] for c in collection],
        "collection_ratios": [round(r, 3) for r in ratios],
        "collection_ratio": round(statistics.median(ratios), 3),
        "shard_store_cpu_us_per_item": round(store_us, 3),
        "inprocess_collector_cpu_us_per_step": [t["step_us"] for t in shares],
        "transport_us_per_transition": [t["transport_us"] for t in shares],
        "transport_shares": [t["share"] for t in shares],
        "transport_share_of_step": statistics.median(t["share"] for t in shares),
        "transport": transport,
        "default": default,
        "scaling": [default, *scaling],
    }
    path = save("collection", result)
    print(
        f"collection ratios {result['collection_ratios']} (median {result['collection_ratio']}); "
        f"transport {100 * result['transport_share_of_step']:.1f}% of a step (median of {result['transport_shares']}) -> {path}"
    )


if __name__ == "__main__":
    main()
