"""The records of n-step transitions: `TransitionBatch`, and `FrameChunk` for image envs. More: docs/modules.md."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import DTypeLike

from common.errors import RefusedInput


class BatchError(RefusedInput):
    """A batch whose columns have the wrong dtype, shape, length or values."""


# Bounds of what a learner can use. A reward or priority beyond them is a
# corrupted message, not an environment's (n-step returns of any real env,
# Atari scores included, stay far below).
MAX_ABS_REWARD = 1e9
MAX_PRIORITY = 1e12
OBS_DTYPES = (np.dtype(np.float32), np.dtype(np.uint8))  # vectors, pixels

# The columns every transition has besides its observations, and their dtypes.
SCALARS: dict[str, np.dtype] = {
    "action": np.dtype(np.int64),
    "reward": np.dtype(np.float32),
    "discount": np.dtype(np.float32),
    "priority": np.dtype(np.float32),
    "policy_version": np.dtype(np.int64),
}
# A TransitionBatch's columns and their dtypes: obs and next_obs are
# (B, *obs_shape), float32 or uint8 by the ObsSpec (None here); the rest are (B,).
COLUMNS: dict[str, np.dtype | None] = {
    "obs": None,
    "action": SCALARS["action"],
    "reward": SCALARS["reward"],
    "next_obs": None,
    "discount": SCALARS["discount"],
    "priority": SCALARS["priority"],
    "policy_version": SCALARS["policy_version"],
}


def _array(name: str, col, dtype: np.dtype | None = None) -> np.ndarray:
    if not isinstance(col, np.ndarray):
        raise BatchError(f"{name}: expected a numpy array, got {type(col).__name__}")
    if dtype is not None and col.dtype != dtype:
        raise BatchError(f"{name}: expected dtype {dtype}, got {col.dtype}")
    if col.ndim == 0:
        raise BatchError(f"{name}: expected a batch dimension, got a scalar")
    return col


def check_scalars(batch: Any, num_actions: int | None) -> int:
    """Check the scalar columns of a TransitionBatch or FrameChunk (or of
    anything with them as attributes); returns their length."""
    n: int | None = None
    for name, dtype in SCALARS.items():
        col = _array(name, getattr(batch, name), dtype)
        if col.ndim != 1:
            raise BatchError(f"{name}: expected one value per transition, got shape {col.shape}")
        if n is None:
            n = int(col.shape[0])
        elif col.shape[0] != n:
            raise BatchError(f"{name}: length {col.shape[0]} differs from action's {n}")
    assert n is not None  # SCALARS is not empty: its first column set n
    for name in ("reward", "discount", "priority"):
        if not np.all(np.isfinite(getattr(batch, name))):
            raise BatchError(f"{name}: contains NaN or inf")
    if n == 0:
        return 0
    if batch.priority.min() < 0 or batch.priority.max() > MAX_PRIORITY:
        raise BatchError(f"priority: must be in [0, {MAX_PRIORITY:g}]")
    if np.abs(batch.reward).max() > MAX_ABS_REWARD:
        raise BatchError(f"reward: magnitude beyond {MAX_ABS_REWARD:g}")
    if batch.discount.min() < 0 or batch.discount.max() > 1:
        raise BatchError("discount: must be in [0, 1]")
    if batch.action.min() < 0:
        raise BatchError("action: must be >= 0")
    if num_actions is not None and batch.action.max() >= num_actions:
        raise BatchError(
            f"action: must be < {num_actions} (the env's number of actions), got {int(batch.action.max())}"
        )
    if batch.policy_version.min() < 0:
        raise BatchError("policy_version: must be >= 0")
    return n


@dataclass(frozen=True, kw_only=True)  # keyword-only: a subclass's fields come first in its own order
class ScalarColumns:
    """The columns of SCALARS, (B,) each: what TransitionBatch and FrameChunk share."""

    action: np.ndarray
    reward: np.ndarray
    discount: np.ndarray
    priority: np.ndarray
    policy_version: np.ndarray

    def __len__(self) -> int:
        return int(self.action.shape[0])


@dataclass(frozen=True)
class TransitionBatch(ScalarColumns):
    """B n-step transitions, column by column.

    reward is the discounted n-step return; discount is gamma^k for the k steps
    actually taken, and 0 when the episode terminated inside them. A truncated
    episode is not terminal: it bootstraps from next_obs like any other.
    priority is the collector's initial priority (|TD error|); policy_version is
    the weights version that chose the first action. obs and next_obs are
    float32 vectors or uint8 image stacks.
    """

    obs: np.ndarray
    next_obs: np.ndarray

    def validate(
        self,
        obs_shape: tuple[int, ...] | None = None,
        num_actions: int | None = None,
        obs_dtype: np.dtype | None = None,
    ) -> TransitionBatch:
        """Raise BatchError unless every column is well formed (and, given
        num_actions, every action one of them); returns self."""
        n = check_scalars(self, num_actions)
        for name in ("obs", "next_obs"):
            col = _array(name, getattr(self, name), obs_dtype)
            if col.dtype not in OBS_DTYPES:
                raise BatchError(f"{name}: expected float32 or uint8, got {col.dtype}")
            if col.shape[0] != n:
                raise BatchError(f"{name}: length {col.shape[0]} differs from action's {n}")
        if self.obs.shape != self.next_obs.shape or self.obs.dtype != self.next_obs.dtype:
            raise BatchError(
                f"next_obs: {self.next_obs.dtype} {self.next_obs.shape} differs from obs {self.obs.dtype} {self.obs.shape}"
            )
        if obs_shape is not None and self.obs.shape[1:] != tuple(obs_shape):
            raise BatchError(f"obs: expected item shape {tuple(obs_shape)}, got {self.obs.shape[1:]}")
        if self.obs.dtype == np.float32 and not (np.all(np.isfinite(self.obs)) and np.all(np.isfinite(self.next_obs))):
            raise BatchError("obs: contains NaN or inf")
        return self

    def take(self, index: np.ndarray | slice) -> TransitionBatch:
        return TransitionBatch(**{f.name: getattr(self, f.name)[index] for f in fields(self)})


@dataclass(frozen=True)
class FrameChunk(ScalarColumns):
    """B n-step transitions of an image env, each distinct frame stored once.

    frames: (F, C, H, W) the chunk's frames, or None when they travel
    compressed: `lz4` holds the F frames compressed one by one, back to back,
    and `lz4_sizes` their F lengths (common/framecodec.py). obs_frames and
    next_obs_frames: (B, stack) int32 indices into the chunk's frames, oldest
    first; -1 is a zero frame (the padding before an episode's first frame).
    frame_ids: (F,) the frames' ids at their collector, `source`: a chunk
    repeats the frames around its edges that its collector's previous chunk
    also carried, and a shard that holds them already stores them only once.
    The scalar columns are those of TransitionBatch.
    """

    frames: np.ndarray | None
    lz4: bytes | None
    lz4_sizes: np.ndarray | None
    frame_ids: np.ndarray
    source: int
    obs_frames: np.ndarray
    next_obs_frames: np.ndarray

    def lz4_frames(self) -> tuple[bytes, np.ndarray]:
        """(lz4, lz4_sizes) of a chunk whose frames travel compressed; BatchError if it has none."""
        if self.lz4 is None or self.lz4_sizes is None:
            raise BatchError("lz4: a chunk without raw frames needs lz4 frames and their lz4_sizes")
        return self.lz4, self.lz4_sizes

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0]) if self.frames is not None else int(self.lz4_frames()[1].shape[0])

    @property
    def nbytes(self) -> int:
        """What it carries: frames (compressed or not), indices and scalars."""
        if self.frames is not None:
            frames = self.frames.nbytes
        else:
            blob, sizes = self.lz4_frames()
            frames = len(blob) + sizes.nbytes
        return frames + sum(getattr(self, f).nbytes for f in ("frame_ids", "obs_frames", "next_obs_frames", *SCALARS))

    def validate(
        self, frame_shape: tuple[int, ...], frame_dtype: np.dtype, stack: int, num_actions: int | None = None
    ) -> FrameChunk:
        """Raise BatchError unless the chunk fits an ObsSpec's frames and stack; returns self."""
        n = check_scalars(self, num_actions)
        if (self.frames is None) == (self.lz4 is None):
            raise BatchError("frames: expected raw frames or lz4 frames, exactly one of them")
        if self.frames is not None:
            _array("frames", self.frames, np.dtype(frame_dtype))
            if self.frames.shape[1:] != tuple(frame_shape):
                raise BatchError(f"frames: expected frames of shape {tuple(frame_shape)}, got {self.frames.shape[1:]}")
            if self.frames.dtype == np.float32 and not np.all(np.isfinite(self.frames)):
                raise BatchError("frames: contains NaN or inf")
        else:
            if not isinstance(self.lz4, bytes):
                raise BatchError("lz4: expected bytes")
            sizes = _array("lz4_sizes", self.lz4_sizes, np.dtype(np.uint32))
            if sizes.ndim != 1 or int(sizes.sum(dtype=np.int64)) != len(self.lz4):
                raise BatchError(f"lz4_sizes: they must add up to the {len(self.lz4)} compressed bytes")
        frames = self.num_frames
        ids = _array("frame_ids", self.frame_ids, np.dtype(np.int64))
        if ids.shape != (frames,) or (frames and (ids.min() < 0 or np.any(np.diff(ids) <= 0))):
            raise BatchError(f"frame_ids: expected {frames} increasing non-negative ids, one per frame")
        if type(self.source) is not int or self.source < 0:
            raise BatchError(f"source: expected a collector index, got {self.source!r}")
        for name in ("obs_frames", "next_obs_frames"):
            col = _array(name, getattr(self, name), np.dtype(np.int32))
            if col.shape != (n, stack):
                raise BatchError(f"{name}: expected shape ({n}, {stack}), got {col.shape}")
            if n and (col.min() < -1 or col.max() >= frames):
                raise BatchError(f"{name}: indices must be in [-1, {frames}) (the chunk's frames)")
        return self

    def take(self, index: slice) -> FrameChunk:
        """Transitions `index` (a slice), with every frame (a chunk is split by transitions only)."""
        keep = {f.name: getattr(self, f.name) for f in fields(self)}
        for name in ("obs_frames", "next_obs_frames", *SCALARS):
            keep[name] = keep[name][index]
        return FrameChunk(**keep)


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


def stacks_of(chunk: FrameChunk, frame_shape: tuple[int, ...], frame_dtype: DTypeLike) -> TransitionBatch:
    """The chunk's transitions with whole stacked observations (N, stack * C, H, W)."""
    from common import framecodec

    frames = (
        chunk.frames
        if chunk.frames is not None
        else framecodec.decompress(framecodec.split(*chunk.lz4_frames()), frame_shape, frame_dtype)
    )
    padded = np.concatenate([np.zeros((1, *frame_shape), frames.dtype), frames])  # index -1: the zero frame
    n, stack = chunk.obs_frames.shape
    as_stacks = lambda index: padded[index.astype(np.int64) + 1].reshape(n, stack * frame_shape[0], *frame_shape[1:])
    return TransitionBatch(
        obs=as_stacks(chunk.obs_frames),
        next_obs=as_stacks(chunk.next_obs_frames),
        **{name: getattr(chunk, name) for name in SCALARS},
    )
