"""Replay in process (no Ray): a shard of 1M items against a plain NumPy ring.

    python tests/bench/replay_bench.py

Insert throughput in chunks of 256 (shard with validation and sum-tree
updates vs a bare ring write) and sample latency of 256 items (prioritized
and uniform shard vs bare uniform indexing), median and p99, measured side by
side in this one process. Results go to docs/bench-results/replay.json.
"""

from __future__ import annotations

import time

import numpy as np
from common_bench import random_chunk, save

from common.batch import COLUMNS, TransitionBatch
from common.config import ReplayConfig
from replay.shard import ReplayShard

CAPACITY, CHUNK, SAMPLE, OBS = 1_000_000, 256, 256, (4,)


class BareRing:
    """The baseline: preallocated columns, a write pointer, uniform indexing."""

    def __init__(self) -> None:
        self.cols = {n: np.zeros((CAPACITY, *(OBS if n in ("obs", "next_obs") else ())), d) for n, d in COLUMNS.items()}
        self.n = 0

    def insert(self, b: TransitionBatch) -> None:
        slots = (self.n + np.arange(len(b))) % CAPACITY
        for name in COLUMNS:
            self.cols[name][slots] = getattr(b, name)
        self.n += len(b)

    def sample(self, rng: np.random.Generator) -> dict:
        idx = rng.integers(0, min(self.n, CAPACITY), SAMPLE)
        return {name: col[idx] for name, col in self.cols.items()}


def time_inserts(insert, chunks) -> float:
    start = time.perf_counter()
    for b in chunks:
        insert(b)
    return len(chunks) * CHUNK / (time.perf_counter() - start)


def latencies_ms(fn, repeats: int = 2000) -> dict:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - t))
    return {"median_ms": float(np.median(times)), "p99_ms": float(np.percentile(times, 99))}


def main() -> None:
    rng = np.random.default_rng(0)
    chunks = [random_chunk(rng, CHUNK, OBS) for _ in range(CAPACITY // CHUNK + 1)]
    cfg = dict(num_shards=1, capacity=CAPACITY, min_size=1000, samples_per_insert=0.0)
    bare, prio, unif = (
        BareRing(),
        ReplayShard(ReplayConfig(prioritized=True, **cfg), OBS, 0),
        ReplayShard(ReplayConfig(prioritized=False, **cfg), OBS, 0),
    )
    result = {"capacity": CAPACITY, "chunk": CHUNK, "sample": SAMPLE}
    for name, target in (("bare_ring", bare), ("shard_prioritized", prio), ("shard_uniform", unif)):
        result[f"insert_per_s_{name}"] = time_inserts(target.insert, chunks)  # fills to capacity and wraps
    result["sample_bare_ring"] = latencies_ms(lambda: bare.sample(rng))
    result["sample_shard_prioritized"] = latencies_ms(lambda: prio.sample(SAMPLE))
    result["sample_shard_uniform"] = latencies_ms(lambda: unif.sample(SAMPLE))
    result["insert_ratio_prioritized_vs_bare"] = (
        result["insert_per_s_shard_prioritized"] / result["insert_per_s_bare_ring"]
    )
    path = save("replay", result)
    for k, v in result.items():
        print(f"{k}: {v}")
    print(f"-> {path}")


if __name__ == "__main__":
    main()
