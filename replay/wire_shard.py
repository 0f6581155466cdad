"""`WireShard`: a ReplayShard that speaks the wire codec, for use across processes.

deploy/ makes this the replay actor. Every payload is a msgpack document,
validated on arrival; a malformed one raises WireError (or ReplayError) and
leaves the shard as it was.

    insert(payload: bytes) -> int                  items accepted (0: rate-limited)
    sample(n) -> bytes                             a "sample" document, always with stats
    update_priorities(payload: bytes) -> int       items updated
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from common import wire
from common.config import ReplayConfig
from replay.shard import ReplayError, ReplayShard

SAMPLE_KIND = "sample"
PRIORITIES_KIND = "priorities"


class WireShard:
    """`snapshot_path`: where save() writes and where a (re)started shard looks
    first; a missing file means start empty, an unreadable one is reported in
    `restore_error` and the shard starts empty rather than not at all."""

    def __init__(self, config: ReplayConfig, obs_shape: tuple[int, ...], seed: int, snapshot_path: str | None = None):
        self.shard = ReplayShard(config, obs_shape, seed)
        self.snapshot_path = snapshot_path
        self.restored_items = 0
        self.restore_error: str | None = None
        if snapshot_path and Path(snapshot_path).exists():
            try:
                self.shard.restore(snapshot_path)
                self.restored_items = self.shard.size
            except ReplayError as e:
                self.restore_error = str(e)

    def insert(self, payload: bytes) -> int:
        return self.shard.insert(wire.decode_batch(payload, validate=False))  # insert() validates

    def sample(self, n: int) -> bytes:
        drawn = self.shard.sample(n)
        body: dict = {"stats": self.shard.stats(), "drawn": None}
        if drawn is not None:
            keys, batch, probs = drawn
            body["drawn"] = {"keys": keys, "batch": wire.batch_to_body(batch), "probs": probs}
        return wire.encode(SAMPLE_KIND, body)

    def update_priorities(self, payload: bytes) -> int:
        body = wire.decode(payload, PRIORITIES_KIND)
        keys = wire.require(body, "keys", np.ndarray, PRIORITIES_KIND)
        priorities = wire.require(body, "priorities", np.ndarray, PRIORITIES_KIND)
        return self.shard.update_priorities(keys, priorities)

    def stats(self) -> dict:
        return {**self.shard.stats(), "restored_items": self.restored_items, "restore_error": self.restore_error, "pid": os.getpid()}

    def save(self, path: str | None = None) -> int:
        """Snapshot atomically to `path` (default: snapshot_path); returns items saved."""
        target = path or self.snapshot_path
        if target is None:
            raise ReplayError("save: no snapshot path given")
        self.shard.save(target)
        return self.shard.size


def encode_priorities(keys: np.ndarray, priorities: np.ndarray) -> bytes:
    return wire.encode(PRIORITIES_KIND, {"keys": np.asarray(keys, np.int64), "priorities": np.asarray(priorities, np.float32)})


def decode_sample(payload: bytes) -> tuple[dict, tuple[np.ndarray, object, np.ndarray] | None]:
    """(stats, (keys, batch, probs) or None) from a "sample" document."""
    body = wire.decode(payload, SAMPLE_KIND)
    stats = wire.require(body, "stats", dict, SAMPLE_KIND)
    drawn = body.get("drawn")
    if drawn is None:
        return stats, None
    where = f"{SAMPLE_KIND}.drawn"
    keys = wire.require(drawn, "keys", np.ndarray, where)
    probs = wire.require(drawn, "probs", np.ndarray, where)
    batch = wire.batch_from_body(wire.require(drawn, "batch", dict, where), f"{where}.batch")
    if not (len(keys) == len(probs) == len(batch)):
        raise wire.WireError(f"{where}: keys, probs and batch lengths differ")
    return stats, (keys, batch, probs)
