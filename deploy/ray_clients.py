"""Thin clients over Ray actor handles: what collectors and the learner are handed.

- `RayBatchSink` (in a collector): encodes each chunk once, sends it to the
  shards round-robin with at most `max_inflight` calls in flight, and resends
  a chunk the rate limiter refused to the next shard (waiting a short
  back-off once all refused), so collectors slow to the learner's pace and
  nothing is lost.
- `RayBatchSource` (in the learner): keeps `prefetch` sample calls in flight,
  each to one shard picked in proportion to its last reported mass; cuts each
  answer into minibatches; batches priority updates per shard.
- `RayWeightsPublisher` (in the learner): one `ray.put` per version, its ref
  sent to every consumer once.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np
import ray
from ray.exceptions import RayActorError

from common import wire
from common.batch import SampledBatch, TransitionBatch
from replay.client import to_minibatches
from replay.sampling import pick_shard
from replay.wire_shard import decode_sample, encode_priorities

# Back-off after a refused insert: doubles from the first to the last value.
INSERT_BACKOFF_S = (0.002, 0.05)
# Priority-update calls a learner may leave unanswered before it waits.
MAX_PENDING_PRIORITY_CALLS = 8


def _accepted(ref) -> bool:
    try:
        return ray.get(ref) > 0
    except RayActorError:  # the shard died; Ray restarts it, meanwhile others take the data
        return False


class RayBatchSink:
    def __init__(self, shards: list, max_inflight: int, first_shard: int = 0):
        self.shards = shards
        self.max_inflight = max_inflight
        self._next = first_shard % len(shards)
        self._inflight: deque = deque()  # (ref, shard index, payload)
        self.refused = 0

    def _submit(self, payload: bytes) -> None:
        j = self._next
        self._next = (self._next + 1) % len(self.shards)
        self._inflight.append((self.shards[j].insert.remote(payload), j, payload))

    def insert(self, batch: TransitionBatch) -> bool:
        """Always True: a refused chunk is kept here and offered again, so this blocks instead."""
        while len(self._inflight) >= self.max_inflight:
            self._settle_oldest()
        self._submit(wire.encode_batch(batch))
        return True

    def flush(self) -> None:
        """Wait until every chunk handed to insert() is stored."""
        while self._inflight:
            self._settle_oldest()

    def _settle_oldest(self) -> None:
        ref, j, payload = self._inflight.popleft()
        backoff = INSERT_BACKOFF_S[0]
        refusals = 0
        while not _accepted(ref):  # rate-limited (or the shard died): offer it to the next shard
            self.refused += 1
            refusals += 1
            # Wait only once every shard has said no: which shard holds an item
            # does not bias the draw (shards are sampled in proportion to their
            # mass), and waiting on one slow shard would stall every collector.
            if refusals % len(self.shards) == 0:
                time.sleep(backoff)
                backoff = min(2 * backoff, INSERT_BACKOFF_S[1])
            j = (j + 1) % len(self.shards)
            ref = self.shards[j].insert.remote(payload)



class RayBatchSource:
    def __init__(self, shards: list, batch_size: int, batches_per_call: int, beta: float, prefetch: int, seed: int):
        self.shards = shards
        self.batch_size, self.batches_per_call = batch_size, batches_per_call
        self.beta, self.prefetch = beta, prefetch
        self._rng = np.random.default_rng(seed)
        # Lists, not arrays: this object is built in the driver and shipped to the
        # learner, where Ray would hand numpy fields back read-only.
        self._masses = [0.0] * len(shards)
        self._ready = [False] * len(shards)
        self._inflight: dict = {}  # ref -> shard index
        self._batches: deque[SampledBatch] = deque()
        self._pending_priorities: list[list] = [[] for _ in shards]
        self._priority_calls: deque = deque()

    def _fill(self) -> None:
        while len(self._inflight) < self.prefetch:
            j = pick_shard(np.array(self._masses), np.array(self._ready), self._rng)
            self._inflight[self.shards[j].sample.remote(self.batch_size * self.batches_per_call)] = j

    def sample(self, timeout_s: float = 0.005) -> SampledBatch | None:
        if not self._batches:
            self._fill()
            done, _ = ray.wait(list(self._inflight), num_returns=1, timeout=timeout_s)
            for ref in done:
                j = self._inflight.pop(ref)
                try:
                    stats, drawn = decode_sample(ray.get(ref))
                except RayActorError:  # the shard died: sample the others until it is back
                    self._masses[j], self._ready[j] = 0.0, False
                    continue
                self._masses[j], self._ready[j] = stats["mass"], stats["ready"]
                if drawn is not None:
                    self._batches.extend(to_minibatches(j, *drawn, batch_size=self.batch_size, beta=self.beta))
            self._fill()
        return self._batches.popleft() if self._batches else None

    def update_priorities(self, sampled: SampledBatch, priorities: np.ndarray) -> None:
        pending = self._pending_priorities[sampled.shard]
        pending.append((sampled.keys, priorities))
        if len(pending) >= self.batches_per_call:
            keys = np.concatenate([k for k, _ in pending])
            prios = np.concatenate([p for _, p in pending])
            pending.clear()
            while len(self._priority_calls) >= MAX_PENDING_PRIORITY_CALLS:
                try:
                    ray.get(self._priority_calls.popleft())
                except RayActorError:
                    pass  # the shard died; its items' priorities died with it
            self._priority_calls.append(self.shards[sampled.shard].update_priorities.remote(encode_priorities(keys, prios)))


class RayWeightsPublisher:
    """Consumers are named actors, looked up at the first publish: the learner
    can then be created before them, and its slow start (torch) overlaps theirs.

    Each consumer has at most one set_weights call in flight; one still busy
    (or restarting) is skipped and gets a later version, so the learner never
    waits on a consumer."""

    def __init__(self, consumer_names: list[str]):
        self.consumer_names = consumer_names
        self._consumers: list | None = None
        self._pending: list = []

    def publish(self, version: int, weights: dict) -> None:
        if self._consumers is None:
            self._consumers = [ray.get_actor(name) for name in self.consumer_names]
            self._pending = [None] * len(self._consumers)
        ref = ray.put(wire.encode_weights(version, weights))  # one put per version
        for i, consumer in enumerate(self._consumers):
            if self._pending[i] is not None and not ray.wait([self._pending[i]], timeout=0)[0]:
                continue
            # A top-level ref argument arrives as the bytes it names.
            self._pending[i] = consumer.set_weights.remote(ref)
