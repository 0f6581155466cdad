"""The small interfaces where actors/, replay/ and learner/ meet. More: docs/modules.md."""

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
