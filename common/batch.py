"""`TransitionBatch`: the one columnar record of n-step transitions."""

from __future__ import annotations

from common.errors import RefusedInput

from dataclasses import dataclass, fields

import numpy as np


class BatchError(RefusedInput):
    """A batch whose columns have the wrong dtype, shape, length or values."""


# Bounds of what a learner can use. A reward or priority beyond them is a
# corrupted message, not an environment's (n-step returns of any real env,
# Atari scores included, stay far below).
MAX_ABS_REWARD = 1e9
MAX_PRIORITY = 1e12


# Column name -> dtype. obs and next_obs are (B, *obs_shape); the rest are (B,).
COLUMNS: dict[str, np.dtype] = {
    "obs": np.dtype(np.float32),
    "action": np.dtype(np.int64),
    "reward": np.dtype(np.float32),
    "next_obs": np.dtype(np.float32),
    "discount": np.dtype(np.float32),
    "priority": np.dtype(np.float32),
    "policy_version": np.dtype(np.int64),
}


@dataclass(frozen=True)
class TransitionBatch:
    """B n-step transitions, column by column.

    reward is the discounted n-step return; discount is gamma^k for the k steps
    actually taken, and 0 when the episode terminated inside them. A truncated
    episode is not terminal: it bootstraps from next_obs like any other.
    priority is the collector's initial priority (|TD error|); policy_version is
    the weights version that chose the first action.
    """

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    discount: np.ndarray
    priority: np.ndarray
    policy_version: np.ndarray

    def __len__(self) -> int:
        return int(self.action.shape[0])

    def validate(self, obs_shape: tuple[int, ...] | None = None, num_actions: int | None = None) -> "TransitionBatch":
        """Raise BatchError unless every column is well formed (and, given
        num_actions, every action one of them); returns self."""
        n = None
        for name, dtype in COLUMNS.items():
            col = getattr(self, name)
            if not isinstance(col, np.ndarray):
                raise BatchError(f"{name}: expected a numpy array, got {type(col).__name__}")
            if col.dtype != dtype:
                raise BatchError(f"{name}: expected dtype {dtype}, got {col.dtype}")
            if col.ndim == 0:
                raise BatchError(f"{name}: expected a batch dimension, got a scalar")
            if n is None:
                n = col.shape[0]
            elif col.shape[0] != n:
                raise BatchError(f"{name}: length {col.shape[0]} differs from obs length {n}")
        for name in ("action", "reward", "discount", "priority", "policy_version"):
            if getattr(self, name).ndim != 1:
                raise BatchError(f"{name}: expected shape ({n},), got {getattr(self, name).shape}")
        if self.obs.shape != self.next_obs.shape:
            raise BatchError(f"next_obs: shape {self.next_obs.shape} differs from obs {self.obs.shape}")
        if obs_shape is not None and self.obs.shape[1:] != tuple(obs_shape):
            raise BatchError(f"obs: expected item shape {tuple(obs_shape)}, got {self.obs.shape[1:]}")
        for name in ("obs", "reward", "next_obs", "discount", "priority"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise BatchError(f"{name}: contains NaN or inf")
        if n == 0:
            return self
        if self.priority.min() < 0 or self.priority.max() > MAX_PRIORITY:
            raise BatchError(f"priority: must be in [0, {MAX_PRIORITY:g}]")
        if np.abs(self.reward).max() > MAX_ABS_REWARD:
            raise BatchError(f"reward: magnitude beyond {MAX_ABS_REWARD:g}")
        if self.discount.min() < 0 or self.discount.max() > 1:
            raise BatchError("discount: must be in [0, 1]")
        if self.action.min() < 0:
            raise BatchError("action: must be >= 0")
        if num_actions is not None and self.action.max() >= num_actions:
            raise BatchError(f"action: must be < {num_actions} (the env's number of actions), got {int(self.action.max())}")
        if self.policy_version.min() < 0:
            raise BatchError("policy_version: must be >= 0")
        return self

    def take(self, index: np.ndarray | slice) -> "TransitionBatch":
        return TransitionBatch(**{f.name: getattr(self, f.name)[index] for f in fields(self)})



@dataclass(frozen=True)
class SampledBatch:
    """A minibatch drawn from replay, with what is needed to send priorities back.

    keys identify items inside `shard` (no hidden "last sampled" state);
    weights are the normalised importance weights (all 1 for uniform replay).
    """

    shard: int
    keys: np.ndarray
    batch: TransitionBatch
    weights: np.ndarray
