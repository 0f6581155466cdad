"""What a collector keeps of its env copies' observations, by ObsSpec. More: docs/modules.md."""

from __future__ import annotations

import numpy as np

from common import framecodec
from common.batch import SCALARS, FrameChunk, TransitionBatch
from common.spaces import ObsSpec


class VectorObs:
    def __init__(self, spec: ObsSpec, num_envs: int):
        self.spec, self.num_envs = spec, num_envs
        self.ref_shape, self.ref_dtype = spec.obs_shape, np.float32
        self._obs: np.ndarray  # set by reset()

    def reset(self, raw) -> None:
        self._obs = self.spec.to_frames(raw)

    def step(self, raw, restart: np.ndarray) -> None:
        self._obs = self.spec.to_frames(raw)  # a new array: refs() taken before stay as they were

    def net_input(self) -> np.ndarray:
        return self._obs

    def refs(self) -> np.ndarray:
        return self._obs

    def chunk(self, columns: dict[str, np.ndarray], compression: str = "none") -> TransitionBatch:
        return TransitionBatch(**columns)

    def in_use(self, *refs: np.ndarray) -> None:
        pass  # nothing to keep: every record holds its observation


class FrameStacker:
    """keep_frames=False (an evaluator): only the stacks, no ids or ring."""

    def __init__(self, spec: ObsSpec, num_envs: int, keep_frames: bool = True, source: int = 0):
        self.spec, self.num_envs, self.keep_frames, self.source = spec, num_envs, keep_frames, source
        self.stack = spec.stack
        self.ref_shape, self.ref_dtype = (self.stack,), np.int64
        E, S = num_envs, self.stack
        self._stacks = np.zeros((E, S, *spec.frame_shape), dtype=spec.dtype)
        self._ids = np.full((E, S), -1, np.int64)
        self._next_id = 0
        capacity = 64 * E if keep_frames else 0  # an evaluator's view stores no frames
        self._ring = np.zeros((capacity, *spec.frame_shape), dtype=spec.dtype)
        self._ring_ids = np.full(capacity, -1, np.int64)
        self._oldest_in_use = 0  # frames with smaller ids may be overwritten

    def reset(self, raw) -> None:
        self.step(raw, np.ones(self.num_envs, dtype=bool))

    def step(self, raw, restart: np.ndarray) -> None:
        frames = self.spec.to_frames(raw)
        E = self.num_envs
        self._stacks[:, :-1] = self._stacks[:, 1:]
        self._stacks[:, -1] = frames
        self._ids[:, :-1] = self._ids[:, 1:]
        new_ids = self._next_id + np.arange(E)
        self._ids[:, -1] = new_ids
        self._next_id += E
        if restart.any():  # a new episode: zeros before its first frame
            self._stacks[restart, :-1] = 0
            self._ids[restart, :-1] = -1
        if self.keep_frames:
            self._store(new_ids, frames)

    def net_input(self) -> np.ndarray:
        """(E, stack * C, H, W): the stacks as the network takes them."""
        return self._stacks.reshape(self.num_envs, -1, *self.spec.frame_shape[1:])

    def refs(self) -> np.ndarray:
        return self._ids.copy()

    def in_use(self, *refs: np.ndarray) -> None:
        """Tell the ring which ids are still needed (everything recorded and not
        yet sent in a chunk, and the current stacks): older frames may go."""
        live = [r[r >= 0] for r in (*refs, self._ids) if r.size]
        self._oldest_in_use = int(min((x.min() for x in live if x.size), default=self._next_id))

    def _store(self, ids: np.ndarray, frames: np.ndarray) -> None:
        slots = ids % len(self._ring)
        if np.any(self._ring_ids[slots] >= self._oldest_in_use):
            self._grow()
            slots = ids % len(self._ring)
        self._ring[slots] = frames
        self._ring_ids[slots] = ids

    def _grow(self) -> None:
        """Double the ring, keeping every frame still in use at its new slot."""
        old_frames, old_ids = self._ring, self._ring_ids
        capacity = 2 * len(old_frames)
        self._ring = np.zeros((capacity, *self.spec.frame_shape), dtype=self.spec.dtype)
        self._ring_ids = np.full(capacity, -1, np.int64)
        keep = old_ids >= self._oldest_in_use
        self._ring[old_ids[keep] % capacity] = old_frames[keep]
        self._ring_ids[old_ids[keep] % capacity] = old_ids[keep]

    def chunk(self, columns: dict[str, np.ndarray], compression: str = "none") -> FrameChunk:
        """The FrameChunk of these transitions: their frames once, and indices."""
        obs_ids, next_ids = columns["obs"], columns["next_obs"]
        ids = np.concatenate([obs_ids.ravel(), next_ids.ravel()])
        used = np.unique(ids[ids >= 0])
        if not self.keep_frames:
            raise RuntimeError("FrameStacker(keep_frames=False) keeps no frames (an evaluator's): it builds no chunks")
        slots = used % len(self._ring)
        if not np.array_equal(self._ring_ids[slots], used):
            raise RuntimeError("a frame was overwritten before its chunk was built (frame ring bookkeeping)")
        frames = self._ring[slots]
        local = lambda refs: np.where(refs < 0, -1, np.searchsorted(used, refs)).astype(np.int32)
        rest: dict[str, np.ndarray] = dict(
            frame_ids=used,
            obs_frames=local(obs_ids),
            next_obs_frames=local(next_ids),
            **{name: columns[name] for name in SCALARS},
        )
        if compression == "lz4":
            blob, sizes = framecodec.compress(frames)
            return FrameChunk(frames=None, lz4=blob, lz4_sizes=sizes, source=self.source, **rest)
        return FrameChunk(frames=frames, lz4=None, lz4_sizes=None, source=self.source, **rest)


def observation_view(
    spec: ObsSpec, num_envs: int, keep_frames: bool = True, source: int = 0
) -> FrameStacker | VectorObs:
    """The view a collector (keep_frames; source: its index) or an evaluator keeps of its copies' observations."""
    return FrameStacker(spec, num_envs, keep_frames, source=source) if spec.is_image else VectorObs(spec, num_envs)
