"""`WireShard`: a ReplayShard that speaks the wire codec, for use across processes. More: docs/modules.md."""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from common import storage, wire
from common.batch import FrameChunk, TransitionBatch, stacks_of
from common.config import ReplayConfig
from common.errors import RefusedInput
from common.spaces import ObsSpec
from replay.shard import ReplayError, ReplayShard

SAMPLE_KIND = "sample"
PRIORITIES_KIND = "priorities"


class WireShard:
    """`snapshot_path`: where save() writes and where a (re)started shard looks
    first; a missing file means start empty, an unreadable one (or one another
    run wrote: `run_id`) is reported in `restore_error` and the shard starts
    empty rather than not at all."""

    def __init__(
        self,
        config: ReplayConfig,
        obs: ObsSpec | tuple[int, ...],
        seed: int,
        snapshot_path: str | None = None,
        num_actions: int | None = None,
        run_id: str | None = None,
    ):
        self.shard = ReplayShard(config, obs, seed, num_actions=num_actions, run_id=run_id)
        self.snapshot_path = snapshot_path
        self.restored_items = 0
        self.restore_error: str | None = None
        if snapshot_path and storage.exists(snapshot_path):
            try:
                self.shard.restore(snapshot_path)
                self.restored_items = self.shard.size
            except ReplayError as e:
                self.restore_error = str(e)

    def insert(self, payload: bytes, n: int) -> int:
        """Store the chunk of n transitions in `payload`. The rate limiter is
        asked first: a refused chunk costs no decoding."""
        if type(n) is not int or n < 0:
            raise ReplayError(f"insert: n must be a non-negative int, got {n!r}")
        if not self.shard.would_accept(n):
            return 0
        # insert() validates the values, against this shard's ObsSpec.
        batch = wire.decode_chunk(payload) if self.shard.spec.is_image else wire.decode_batch(payload, validate=False)
        if len(batch) != n:
            raise ReplayError(f"insert: the payload holds {len(batch)} transitions, the call says {n}")
        return self.shard.insert(batch)

    def sample(self, n: int) -> bytes:
        """A "sample" document. An image shard's carries each distinct frame
        once (lz4 pieces as stored) and indices, not whole stacks: for Atari a
        request of 256 is a few hundred KB instead of 14 MB."""
        spec = self.shard.spec
        drawn = self.shard.sample(n, frames_once=spec.is_image)
        body: dict[str, Any] = {"stats": self.shard.stats(), "drawn": None}
        if drawn is not None:
            keys, batch, probs = drawn
            if isinstance(batch, FrameChunk):  # an image shard's frames-once draw
                body["drawn"] = {
                    "keys": keys,
                    "frames": wire.chunk_to_body(batch),
                    "probs": probs,
                    "frame_shape": list(spec.frame_shape),
                    "frame_dtype": spec.dtype,
                }
            else:
                body["drawn"] = {"keys": keys, "batch": wire.batch_to_body(batch), "probs": probs}
        return wire.encode(SAMPLE_KIND, body)

    def update_priorities(self, payload: bytes) -> int:
        body = wire.decode(payload, PRIORITIES_KIND)
        keys = wire.require(body, "keys", np.ndarray, PRIORITIES_KIND)
        priorities = wire.require(body, "priorities", np.ndarray, PRIORITIES_KIND)
        return self.shard.update_priorities(keys, priorities)

    def stats(self) -> dict[str, Any]:
        return {
            **self.shard.stats(),
            "restored_items": self.restored_items,
            "restore_error": self.restore_error,
            "pid": os.getpid(),
        }

    def save(self, path: str | None = None) -> int:
        """Snapshot atomically to `path` (default: snapshot_path); returns items saved."""
        target = path or self.snapshot_path
        if target is None:
            raise ReplayError("save: no snapshot path given")
        self.shard.save(target)
        return self.shard.size


def encode_priorities(keys: np.ndarray, priorities: np.ndarray) -> bytes:
    return wire.encode(
        PRIORITIES_KIND, {"keys": np.asarray(keys, np.int64), "priorities": np.asarray(priorities, np.float32)}
    )


def _stacks_from(drawn: dict[str, Any], where: str) -> TransitionBatch:
    """An image shard's frames-once answer, checked, as whole stacks."""
    shape = wire.require(drawn, "frame_shape", list, where)
    dtype = wire.require(drawn, "frame_dtype", str, where)
    if len(shape) != 3 or not all(type(d) is int and 0 < d <= 4096 for d in shape) or dtype not in ("uint8", "float32"):
        raise wire.WireError(f"{where}: frame_shape must be 3 positive sizes and frame_dtype uint8 or float32")
    chunk = wire.chunk_from_body(wire.require(drawn, "frames", dict, where))
    try:
        chunk.validate(tuple(shape), np.dtype(dtype), chunk.obs_frames.shape[1] if chunk.obs_frames.ndim == 2 else 0)
        return stacks_of(chunk, tuple(shape), dtype)
    except RefusedInput as e:
        raise wire.WireError(f"{where}.frames: {e}") from None


def decode_sample(payload: bytes) -> tuple[dict[str, Any], tuple[np.ndarray, object, np.ndarray] | None]:
    """(stats, (keys, batch, probs) or None) from a "sample" document; raises
    WireError for anything a learner could not use."""
    body = wire.decode(payload, SAMPLE_KIND)
    stats = wire.require(body, "stats", dict, SAMPLE_KIND)
    where = f"{SAMPLE_KIND}.stats"
    mass = wire.require(stats, "mass", (int, float), where)
    if not (math.isfinite(mass) and mass >= 0):
        raise wire.WireError(f"{where}.mass: must be finite and >= 0")
    wire.require(stats, "ready", bool, where)
    drawn = wire.require(body, "drawn", (dict, type(None)), SAMPLE_KIND)
    if drawn is None:
        return stats, None
    where = f"{SAMPLE_KIND}.drawn"
    keys = wire.require(drawn, "keys", np.ndarray, where)
    probs = wire.require(drawn, "probs", np.ndarray, where)
    if "frames" in drawn:
        batch = _stacks_from(drawn, where)
    else:
        batch = wire.batch_from_body(wire.require(drawn, "batch", dict, where), f"{where}.batch")
    if keys.dtype != np.int64 or keys.ndim != 1 or probs.dtype != np.float64 or probs.ndim != 1:
        raise wire.WireError(f"{where}: keys must be 1-D int64 and probs 1-D float64")
    if not (len(keys) == len(probs) == len(batch)):
        raise wire.WireError(f"{where}: keys, probs and batch lengths differ")
    if len(probs) and not (np.all(probs > 0) and np.all(probs <= 1)):
        raise wire.WireError(f"{where}.probs: must be in (0, 1]")
    return stats, (keys, batch, probs)
