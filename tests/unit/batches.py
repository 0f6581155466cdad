"""Random transitions, for the tests that need a valid batch whatever its values."""

import numpy as np

from common.batch import TransitionBatch


def random_batch(n: int, obs_dim: int, seed: int = 0, policy_version: np.ndarray | None = None) -> TransitionBatch:
    """`n` transitions with normal observations (`obs_dim` floats) and rewards, actions of 2, discount 0.99,
    priority 1 and policy version `policy_version` (0 when not given)."""
    rng = np.random.default_rng(seed)
    return TransitionBatch(
        obs=rng.normal(size=(n, obs_dim)).astype(np.float32),
        action=rng.integers(0, 2, n),
        reward=rng.normal(size=n).astype(np.float32),
        next_obs=rng.normal(size=(n, obs_dim)).astype(np.float32),
        discount=np.full(n, 0.99, np.float32),
        priority=np.ones(n, np.float32),
        policy_version=np.zeros(n, np.int64) if policy_version is None else policy_version,
    )
