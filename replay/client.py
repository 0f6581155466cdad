"""`LocalReplay`: the sharded client over in-process shards.

It is the BatchSink and BatchSource of --local mode and of unit tests; the
Ray client in deploy/ does the same over actor handles, with the same shard
choice (replay.sampling). Inserts go round-robin across shards.
"""

from __future__ import annotations

import numpy as np

from common.batch import SampledBatch, TransitionBatch
from replay.sampling import importance_weights, pick_shard, split_minibatches
from replay.shard import ReplayShard


class LocalReplay:
    def __init__(self, shards: list[ReplayShard], batch_size: int, batches_per_call: int, beta: float, seed: int):
        self.shards = shards
        self.batch_size = batch_size
        self.batches_per_call = batches_per_call
        self.beta = beta
        self._rng = np.random.default_rng(seed)
        self._next_insert = 0
        self._ready: list[SampledBatch] = []

    def insert(self, batch: TransitionBatch) -> bool:
        """Try each shard from the next in turn; False when all are rate-limited."""
        for _ in range(len(self.shards)):
            shard = self.shards[self._next_insert]
            self._next_insert = (self._next_insert + 1) % len(self.shards)
            if shard.insert(batch):
                return True
        return False

    def sample(self) -> SampledBatch | None:
        if not self._ready:
            self._ready = self._fetch()
        return self._ready.pop() if self._ready else None

    def _fetch(self) -> list[SampledBatch]:
        masses = np.array([s.mass() for s in self.shards])
        ready = np.array([s.ready() for s in self.shards])
        j = pick_shard(masses, ready, self._rng)
        drawn = self.shards[j].sample(self.batch_size * self.batches_per_call)
        if drawn is None:
            return []
        return to_minibatches(j, *drawn, batch_size=self.batch_size, beta=self.beta)

    def update_priorities(self, sampled: SampledBatch, priorities: np.ndarray) -> None:
        self.shards[sampled.shard].update_priorities(sampled.keys, priorities)

    def size(self) -> int:
        return sum(s.size for s in self.shards)


def to_minibatches(
    shard: int, keys: np.ndarray, batch: TransitionBatch, probs: np.ndarray, batch_size: int, beta: float
) -> list[SampledBatch]:
    """Cut one shard's draw into minibatches with their importance weights."""
    return [
        SampledBatch(shard=shard, keys=keys[s], batch=batch.take(s), weights=importance_weights(probs[s], beta))
        for s in split_minibatches(len(keys), batch_size)
    ]
