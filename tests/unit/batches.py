"""Random transitions, for the tests that need a valid batch whatever its values."""

import numpy as np

from common.batch import SampledBatch, TransitionBatch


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


def constant_batch(
    n: int, obs: float = 0.0, obs_dim: int = 1, reward=0.0, discount: float = 1.0, policy_version: int = 0
) -> TransitionBatch:
    """`n` transitions from and to the observation of `obs_dim` entries `obs`, action 0, priority 1, these
    rewards (one, or one each), discount and policy version: a batch whose every value the test chose."""
    return TransitionBatch(
        obs=np.full((n, obs_dim), obs, np.float32),
        action=np.zeros(n, np.int64),
        reward=np.broadcast_to(np.asarray(reward, np.float32), (n,)).copy(),
        next_obs=np.full((n, obs_dim), obs, np.float32),
        discount=np.full(n, discount, np.float32),
        priority=np.ones(n, np.float32),
        policy_version=np.full(n, policy_version, np.int64),
    )


def one_step_rewards(rewards: np.ndarray) -> SampledBatch:
    """A sampled minibatch of one-step episodes from one state (obs 1.0), action 0, these
    rewards, terminal (discount 0), weight 1: what a learner of a reward's distribution learns from."""
    n = len(rewards)
    batch = constant_batch(n, obs=1.0, reward=rewards, discount=0.0)
    return SampledBatch(shard=0, keys=np.arange(n), batch=batch, weights=np.ones(n, np.float32))


class FixedSource:
    """A learner's batch source that always answers the same minibatch and keeps the priorities it is given."""

    def __init__(self, sampled: SampledBatch):
        self.sampled, self.priorities = sampled, []

    def sample(self) -> SampledBatch:
        return self.sampled

    def update_priorities(self, sampled, priorities) -> None:
        self.priorities.append(np.asarray(priorities))


class NoPublisher:
    def publish(self, version, weights) -> None:
        pass
