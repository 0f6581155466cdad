"""`ReplayShard`: one slice of the replay, a preallocated ring plus a sum-tree.

A key is the shard's epoch and an insert counter: item k lives in slot
k % capacity until it is overwritten, so a key also says whether its item is
still there, and keys travel with the data (no hidden "last sampled" state
between calls). The epoch is drawn anew by every shard object, so keys a
learner still holds from a shard's earlier process (killed, restarted, maybe
restored from an older snapshot) never name an item of the new one.

    shard.insert(batch)                      -> items accepted (0: rate-limited)
    keys, batch, probs = shard.sample(n)     -> or None when sampling must wait
    shard.update_priorities(keys, new_prios) -> items updated (stale keys skipped)
"""

from __future__ import annotations

from common.errors import RefusedInput

import math
import os
from pathlib import Path

import numpy as np

from common import wire
from common.batch import COLUMNS, MAX_PRIORITY, BatchError, TransitionBatch
from common.config import ReplayConfig
from common.files import write_atomic
from replay.limiter import RateLimiter
from replay.sumtree import SumTree

SNAPSHOT_KIND = "replay_snapshot"
# key = epoch << COUNTER_BITS | insert counter: 2^40 inserts per shard object,
# 2^22 epochs (an int64 key).
COUNTER_BITS = 40
_COUNTER_MASK = (1 << COUNTER_BITS) - 1


def counter_of(keys: np.ndarray) -> np.ndarray:
    """The insert counter of each key (its epoch bits dropped)."""
    return np.asarray(keys, np.int64) & _COUNTER_MASK


def _new_epoch() -> int:
    """Random, not seeded: a restarted shard is built with the same seed."""
    return 1 + int.from_bytes(os.urandom(3), "big") % ((1 << 22) - 1)


class ReplayError(RefusedInput):
    """Input the shard refuses (its contents stay as they were)."""


class ReplayShard:
    def __init__(
        self, config: ReplayConfig, obs_shape: tuple[int, ...], seed: int, num_actions: int | None = None, run_id: str | None = None
    ):
        self.config = config
        # Snapshots carry the run's id; a snapshot of another run is refused.
        self.run_id = run_id
        self.obs_shape = tuple(obs_shape)
        self.num_actions = num_actions  # given: inserts with other actions are refused
        self.capacity = config.capacity // config.num_shards
        self.min_size = math.ceil(config.min_size / config.num_shards)
        self.limiter = RateLimiter(config.samples_per_insert, config.rate_tolerance, self.min_size)
        self._rng = np.random.default_rng(seed)
        self._columns = {
            name: np.zeros((self.capacity, *self._item_shape(name)), dtype=dtype)
            for name, dtype in COLUMNS.items()
        }
        self._tree = SumTree(self.capacity) if config.prioritized else None
        self.inserted = 0  # items inserted so far; the next item gets this counter
        self.epoch = _new_epoch()
        self.sampled = 0
        self.refused_inserts = 0
        self.refused_samples = 0

    def _item_shape(self, column: str) -> tuple[int, ...]:
        return self.obs_shape if column in ("obs", "next_obs") else ()

    @property
    def size(self) -> int:
        return min(self.inserted, self.capacity)

    def _priority_weight(self, priority: np.ndarray) -> np.ndarray:
        return (np.asarray(priority, np.float64) + self.config.priority_eps) ** self.config.alpha

    # -- insert ------------------------------------------------------------

    def insert(self, batch: TransitionBatch) -> int:
        """Append `batch` (FIFO eviction); returns items accepted, 0 when rate-limited."""
        try:
            batch.validate(self.obs_shape, self.num_actions)
        except BatchError as e:
            raise ReplayError(f"insert refused: {e}") from None
        n = len(batch)
        if n == 0:
            return 0  # nothing to store (and no ring slot to start at)
        if not self.would_accept(n):
            return 0
        size_before = self.size
        if n > self.capacity:  # only the newest `capacity` items can stay
            batch = batch.take(slice(n - self.capacity, n))
            self.inserted += n - self.capacity
            n = self.capacity
        # Contiguous slots, in at most two pieces where the ring wraps: slice
        # copies, several times cheaper than assigning through an index array.
        first = self.inserted % self.capacity
        head = min(n, self.capacity - first)
        for name in COLUMNS:
            column, values = self._columns[name], getattr(batch, name)
            column[first:first + head] = values[:head]
            column[:n - head] = values[head:]
        if self._tree is not None:
            weights = self._priority_weight(batch.priority)
            self._tree.set_range(first, weights[:head])
            self._tree.set_range(0, weights[head:])
        self.inserted += n
        self.limiter.record_insert(len(batch), size_before)
        return len(batch)

    def would_accept(self, n: int) -> bool:
        """Whether the rate limiter lets an insert of n items in now; a no counts
        as a refused insert (WireShard asks before it decodes a payload)."""
        if self.limiter.can_insert(n, self.size):
            return True
        self.refused_inserts += 1
        return False

    # -- sample ------------------------------------------------------------

    def sample(self, n: int) -> tuple[np.ndarray, TransitionBatch, np.ndarray] | None:
        """n items with their keys and draw probabilities, or None (wait)."""
        if n < 1:
            raise ReplayError(f"sample size must be >= 1, got {n}")
        if not self.limiter.can_sample(n, self.size):
            self.refused_samples += 1
            return None
        size = self.size
        if self._tree is not None:
            # Stratified draws come out in slot order; shuffle so any slice
            # of the result is itself an honest sample.
            slots = self._rng.permutation(self._tree.sample(n, self._rng))
            probs = self._tree.get(slots) / self._tree.total
        else:
            keys = self.inserted - size + self._rng.integers(0, size, n)
            slots = keys % self.capacity
            probs = np.full(n, 1.0 / size)
        self.limiter.record_sample(n)
        self.sampled += n
        batch = TransitionBatch(**{name: self._columns[name][slots] for name in COLUMNS})
        return self._keys_of(slots), batch, probs

    def key_of(self, counters: np.ndarray) -> np.ndarray:
        """The keys this shard gives the items with these insert counters."""
        return np.asarray(counters, np.int64) | (self.epoch << COUNTER_BITS)

    def _keys_of(self, slots: np.ndarray) -> np.ndarray:
        # The newest counter stored in each slot, tagged with this shard's epoch.
        newest = self.inserted - 1
        return (slots + self.capacity * ((newest - slots) // self.capacity)) | (self.epoch << COUNTER_BITS)

    # -- priorities --------------------------------------------------------

    def update_priorities(self, keys: np.ndarray, priorities: np.ndarray) -> int:
        """Set new priorities; items overwritten since they were sampled are skipped."""
        keys = np.asarray(keys)
        priorities = np.asarray(priorities)
        if keys.shape != priorities.shape or keys.ndim != 1:
            raise ReplayError(f"update_priorities: keys {keys.shape} and priorities {priorities.shape} must be equal 1-D shapes")
        if keys.dtype != np.int64:
            raise ReplayError(f"update_priorities: keys must be int64, got {keys.dtype}")
        if not np.issubdtype(priorities.dtype, np.floating):
            raise ReplayError(f"update_priorities: priorities must be floats, got {priorities.dtype}")
        if not np.all(np.isfinite(priorities)) or np.any(priorities < 0) or np.any(priorities > MAX_PRIORITY):
            raise ReplayError(f"update_priorities: priorities must be finite and in [0, {MAX_PRIORITY:g}]")
        if self._tree is None:
            return 0
        counter = keys & _COUNTER_MASK
        # Keys of another epoch (an earlier process of this shard) or of
        # overwritten items are skipped.
        live = ((keys >> COUNTER_BITS) == self.epoch) & (counter >= self.inserted - self.size) & (counter < self.inserted)
        self._tree.set(counter[live] % self.capacity, self._priority_weight(priorities[live]))
        return int(live.sum())

    # -- introspection -----------------------------------------------------

    def mass(self) -> float:
        """What this shard weighs in a draw across shards: priority mass or size."""
        return self._tree.total if self._tree is not None else float(self.size)

    def ready(self) -> bool:
        return self.size >= self.min_size

    def stats(self) -> dict:
        return {
            "size": self.size,
            "capacity": self.capacity,
            "inserted": self.inserted,
            "sampled": self.sampled,
            "mass": self.mass(),
            "ready": self.ready(),
            "refused_inserts": self.refused_inserts,
            "refused_samples": self.refused_samples,
        }

    # -- snapshots ---------------------------------------------------------

    def snapshot(self) -> bytes:
        """The shard's contents as one msgpack document (oldest item first)."""
        size = self.size
        order = (self.inserted - size + np.arange(size)) % self.capacity
        body = {
            "run_id": self.run_id,
            "capacity": self.capacity,
            "obs_shape": list(self.obs_shape),
            "inserted": self.inserted,
            "sampled": self.sampled,
            "columns": {name: self._columns[name][order] for name in COLUMNS},
            "tree": self._tree.get(order) if self._tree is not None else None,
        }
        return wire.encode(SNAPSHOT_KIND, body)

    def load_snapshot(self, data: bytes) -> None:
        """Replace the contents with a snapshot's; on any error nothing changes."""
        body = wire.decode(data, SNAPSHOT_KIND)
        where = "replay snapshot"
        capacity = wire.require(body, "capacity", int, where)
        obs_shape = tuple(wire.require(body, "obs_shape", list, where))
        inserted = wire.require(body, "inserted", int, where)
        sampled = wire.require(body, "sampled", int, where)
        run_id = body.get("run_id")
        if not isinstance(run_id, (str, type(None))):
            raise wire.WireError(f"{where}.run_id: expected a string, got {wire.shown(run_id)}")
        if not all(type(d) is int and d >= 0 for d in obs_shape):
            raise wire.WireError(f"{where}.obs_shape: expected non-negative integers")
        if self.run_id is not None and run_id != self.run_id:
            raise wire.WireError(f"{where}: made by run {wire.shown(run_id)}, not this run ({self.run_id!r}): not restored")
        if capacity != self.capacity or obs_shape != self.obs_shape:
            raise wire.WireError(
                f"{where}: made for capacity {capacity} and obs shape {obs_shape}, "
                f"this shard has {self.capacity} and {self.obs_shape}"
            )
        if inserted < 0 or sampled < 0 or inserted > _COUNTER_MASK:
            raise wire.WireError(f"{where}: inserted and sampled must be in [0, 2^{COUNTER_BITS})")
        batch = wire.batch_from_body(wire.require(body, "columns", dict, where), f"{where}.columns")
        try:
            batch.validate(self.obs_shape, self.num_actions)
        except BatchError as e:
            raise wire.WireError(f"{where}.columns: {e}") from None
        size = len(batch)
        if size != min(inserted, capacity):
            raise wire.WireError(f"{where}: holds {size} items but says {inserted} were inserted")
        tree = body.get("tree")
        if self._tree is not None:
            if (
                not isinstance(tree, np.ndarray) or tree.dtype.kind != "f" or tree.shape != (size,)
                or not np.all(np.isfinite(tree)) or np.any(tree < 0) or np.any(tree > self._priority_weight(MAX_PRIORITY))
            ):
                raise wire.WireError(f"{where}: tree priorities missing or malformed")
            if size and not tree.sum() > 0:
                raise wire.WireError(f"{where}: {size} items but zero total priority")
        # Validated: now replace, slot by slot as the ring would have laid them out.
        slots = (inserted - size + np.arange(size)) % self.capacity
        for name in COLUMNS:
            self._columns[name][slots] = getattr(batch, name)
        if self._tree is not None:
            self._tree = SumTree(self.capacity)
            self._tree.set(slots, tree)
        self.inserted, self.sampled = inserted, sampled
        self.epoch = _new_epoch()  # keys handed out before the restore name nothing now
        # Reverb issue 103: a restored limiter must not block inserts forever.
        self.limiter.reset()

    def save(self, path: str | Path) -> None:
        """Write a snapshot atomically: a crash mid-write leaves the old file intact."""
        write_atomic(Path(path), self.snapshot())

    def restore(self, path: str | Path) -> None:
        path = Path(path)
        try:
            data = path.read_bytes()
        except OSError as e:
            raise ReplayError(f"{path}: cannot read replay snapshot ({e})") from None
        try:
            self.load_snapshot(data)
        except wire.WireError as e:
            raise ReplayError(f"{path}: {e}") from None
