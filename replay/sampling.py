"""Drawing across shards so that the union is an honest sample of the replay. More: docs/modules.md."""

from __future__ import annotations

import numpy as np


def pick_shard(masses: np.ndarray, ready: np.ndarray, rng: np.random.Generator) -> int:
    """A shard chosen in proportion to its mass.

    A shard not (yet) ready to be sampled gets the mean mass of the ready
    ones (1 when none is), so it keeps being probed until it is ready: its
    answers carry no data, so the draw among ready shards stays exactly
    proportional to their mass.
    """
    masses = np.maximum(np.asarray(masses, np.float64), 0.0)
    ready = np.asarray(ready, dtype=bool)
    probe = masses[ready].mean() if ready.any() and masses[ready].sum() > 0 else 1.0
    weights = np.where(ready, masses, probe)
    return int(rng.choice(len(weights), p=weights / weights.sum()))


def importance_weights(probs: np.ndarray, beta: float) -> np.ndarray:
    """(1/p)^beta, normalised so the largest weight in the batch is 1: written
    (p_min / p)^beta, which stays in (0, 1] however small p is (1/p itself
    overflows for p below about 1e-308)."""
    p = np.asarray(probs, np.float64)
    return np.asarray((p.min() / p) ** beta, np.float32)


def split_minibatches(total: int, batch_size: int) -> list[slice]:
    """Slices cutting `total` items into consecutive minibatches of batch_size."""
    return [slice(i, i + batch_size) for i in range(0, total - batch_size + 1, batch_size)]
