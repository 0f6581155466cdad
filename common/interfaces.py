"""The small interfaces where actors/, replay/ and learner/ meet.

They never import each other: deploy/ hands each component objects that
satisfy these protocols (plain local objects in tests and --local mode, thin
clients over Ray actor handles in a job).

Collector loop:                           Learner loop:
    batch = assemble(...)                     sampled = sampler.sample()
    sink.insert(batch)                        if sampled is None: wait
    every few steps: apply newest set_weights      loss, prios = update(sampled)
                                              sampler.update_priorities(sampled, prios)
                                              every K: publisher.publish(version, weights)
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from common.batch import FrameChunk, SampledBatch, TransitionBatch


class BatchSink(Protocol):
    def insert(self, batch: TransitionBatch | FrameChunk) -> bool:
        """Store the batch; False means "not now" (the rate limiter): offer it again later."""


class BatchSource(Protocol):
    def sample(self) -> SampledBatch | None:
        """A minibatch, or None when none is ready yet (too little data, rate limit)."""

    def update_priorities(self, sampled: SampledBatch, priorities: np.ndarray) -> None:
        """New priorities for the items of `sampled`, routed to the shard it came from."""


class WeightsPublisher(Protocol):
    def publish(self, version: int, weights: dict[str, np.ndarray]) -> None:
        """Make `weights` (the online network only) the newest version for every consumer."""
