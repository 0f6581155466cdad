"""Drawing across shards so that the union is an honest sample of the replay.

Each sample request goes to one shard, picked with probability proportional
to its mass (priority mass when prioritized, size when uniform). An item with
priority p in a shard of mass m is then drawn with probability
(m / M) * (p / m) = p / M: exactly its share of the whole replay's mass M.
Importance weights are normalised by the batch maximum, in which the
shard-level factors cancel, so they need only the in-shard probabilities.
"""

from __future__ import annotations

import numpy as np


def pick_shard(masses: np.ndarray, ready: np.ndarray, rng: np.random.Generator) -> int | None:
    """A ready shard chosen in proportion to its mass, or None if none is ready."""
    weights = np.where(ready, np.maximum(np.asarray(masses, np.float64), 0.0), 0.0)
    total = weights.sum()
    if total <= 0:
        return None
    return int(rng.choice(len(weights), p=weights / total))


def importance_weights(probs: np.ndarray, beta: float) -> np.ndarray:
    """(1/p)^beta, normalised so the largest weight in the batch is 1."""
    w = np.asarray(probs, np.float64) ** (-beta)
    return (w / w.max()).astype(np.float32)


def split_minibatches(total: int, batch_size: int) -> list[slice]:
    """Slices cutting `total` items into consecutive minibatches of batch_size."""
    return [slice(i, i + batch_size) for i in range(0, total - batch_size + 1, batch_size)]
