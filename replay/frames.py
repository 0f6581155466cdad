"""`FrameRing`: an image shard's frames, each stored once, addressed by a global frame key. More: docs/modules.md."""

from __future__ import annotations

import numpy as np

from common import framecodec


class FrameRing:
    def __init__(self, capacity: int, frame_shape: tuple[int, ...], dtype: str, compressed: bool):
        self.capacity, self.frame_shape, self.dtype, self.compressed = (
            capacity,
            tuple(frame_shape),
            np.dtype(dtype),
            compressed,
        )
        self.frame_nbytes = int(np.prod(frame_shape)) * self.dtype.itemsize
        self.inserted = 0  # frames appended so far; the next one gets this key
        if compressed:
            self._pieces: list[bytes] = [b""] * capacity
            self._held = 0  # compressed bytes of the frames in the ring
        else:
            self._frames = np.zeros((capacity, *frame_shape), dtype=self.dtype)

    @property
    def oldest(self) -> int:
        """The oldest key still stored."""
        return max(0, self.inserted - self.capacity)

    def append_raw(self, frames: np.ndarray) -> int:
        """Store frames (F, *frame_shape); returns the key of the first."""
        if self.compressed:
            return self.append_pieces(framecodec.compress_pieces(frames))
        first = self.inserted
        slots = (first + np.arange(len(frames))) % self.capacity
        self._frames[slots] = frames
        self.inserted += len(frames)
        return first

    def append_pieces(self, pieces: list[bytes]) -> int:
        """Store lz4-compressed frames (one bytes object each) in a compressed ring; returns the key of the first."""
        first = self.inserted
        for i, piece in enumerate(pieces):
            slot = (first + i) % self.capacity
            self._held += len(piece) - len(self._pieces[slot])
            self._pieces[slot] = piece
        self.inserted += len(pieces)
        return first

    def stacks(self, keys: np.ndarray) -> np.ndarray:
        """Observations (N, stack * C, H, W) from frame keys (N, stack); a key of -1 is a zero frame."""
        n, stack = keys.shape
        flat = keys.reshape(-1)
        present = flat >= 0
        if self.compressed:
            wanted, where = np.unique(flat[present], return_inverse=True)
            decoded = framecodec.decompress(
                [self._pieces[k % self.capacity] for k in wanted.tolist()], self.frame_shape, self.dtype
            )
            out = np.zeros((len(flat), *self.frame_shape), dtype=self.dtype)
            out[present] = decoded[where]
        else:
            out = self._frames[np.where(present, flat, 0) % self.capacity]
            out[~present] = 0
        c, h, w = self.frame_shape
        return out.reshape(n, stack * c, h, w)

    def distinct(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, list[bytes] | None, np.ndarray]:
        """The distinct frames `keys` use, once: (their keys, raw frames or
        compressed pieces, each key's index into them (-1 stays -1))."""
        flat = keys.reshape(-1)
        used, where = np.unique(flat[flat >= 0], return_inverse=True)
        index = np.full(flat.shape, -1, np.int32)
        index[flat >= 0] = where
        if self.compressed:
            return used, None, [self._pieces[k % self.capacity] for k in used.tolist()], index.reshape(keys.shape)
        return used, self._frames[used % self.capacity], None, index.reshape(keys.shape)

    def nbytes(self) -> int:
        """The memory the stored frames take (compressed: their compressed bytes)."""
        if self.compressed:
            return self._held
        return min(self.inserted, self.capacity) * self.frame_nbytes

    # -- snapshots: the stored frames, oldest first ---------------------------

    def stored(self, first: int) -> tuple[np.ndarray | None, list[bytes] | None]:
        """The frames with keys first .. inserted-1 (raw, or compressed pieces)."""
        keys = np.arange(first, self.inserted)
        if self.compressed:
            return None, [self._pieces[k % self.capacity] for k in keys.tolist()]
        return self._frames[keys % self.capacity], None

    def replace(self, first: int, frames: np.ndarray | None, pieces: list[bytes] | None) -> None:
        """Hold exactly the frames with keys first .. first + count - 1 (a restore)."""
        given = pieces if pieces is not None else frames
        assert given is not None, "a restore gives frames or pieces"
        count = len(given)
        self.inserted = first
        if self.compressed:
            self._pieces = [b""] * self.capacity
            self._held = 0
        else:
            self._frames[:] = 0
        if pieces is not None:  # a snapshot holds pieces only if this ring is compressed
            self.append_pieces(pieces)
        elif frames is not None:
            self.append_raw(frames)
        assert self.inserted == first + count
