"""A vectorised sum-tree for proportional prioritized sampling. More: docs/modules.md."""

from __future__ import annotations

import numpy as np


class SumTree:
    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.capacity = capacity
        self._leaves = 1 << max(0, (capacity - 1).bit_length())  # power of two >= capacity
        self._tree = np.zeros(2 * self._leaves, dtype=np.float64)  # node 1 is the root

    @property
    def total(self) -> float:
        return float(self._tree[1])

    def get(self, index: np.ndarray) -> np.ndarray:
        leaves: np.ndarray = self._tree[self._leaves + np.asarray(index)]
        return leaves

    def set(self, index: np.ndarray, value: np.ndarray | float) -> None:
        """Set leaves `index` to `value` (for repeated indices the last value wins)."""
        index = np.asarray(index, dtype=np.int64).ravel()
        value = np.broadcast_to(np.asarray(value, dtype=np.float64), index.shape)
        if index.size == 0:
            return
        if np.any((index < 0) | (index >= self.capacity)):
            raise IndexError("sum-tree index out of range")
        if np.any(~np.isfinite(value) | (value < 0)):
            raise ValueError("priorities must be finite and >= 0")
        # Keep the last occurrence of each index, so the result does not depend
        # on how numpy orders repeated fancy-index writes.
        rev_unique, rev_pos = np.unique(index[::-1], return_index=True)
        nodes = rev_unique + self._leaves
        self._tree[nodes] = value[::-1][rev_pos]
        # Walk up level by level; `nodes` stays sorted, so dropping repeats
        # needs only a comparison with the neighbour, not another sort.
        for _ in range(self._leaves.bit_length() - 1):
            nodes = nodes >> 1
            nodes = nodes[np.concatenate(([True], nodes[1:] != nodes[:-1]))]
            self._tree[nodes] = self._tree[2 * nodes] + self._tree[2 * nodes + 1]

    def set_range(self, start: int, value: np.ndarray) -> None:
        """Set leaves start .. start+len(value)-1 (no wrap-around).

        The ring writes contiguous slots; their parents form a contiguous
        range at every level, so slices replace fancy indexing and the
        de-duplication of set() (several times faster for an insert chunk).
        """
        value = np.asarray(value, dtype=np.float64).ravel()
        end = start + value.size
        if value.size == 0:
            return
        if start < 0 or end > self.capacity:
            raise IndexError("sum-tree range out of bounds")
        if np.any(~np.isfinite(value) | (value < 0)):
            raise ValueError("priorities must be finite and >= 0")
        lo, hi = start + self._leaves, end - 1 + self._leaves
        self._tree[lo : hi + 1] = value
        while lo > 1:
            lo, hi = lo >> 1, hi >> 1
            self._tree[lo : hi + 1] = self._tree[2 * lo : 2 * hi + 2 : 2] + self._tree[2 * lo + 1 : 2 * hi + 2 : 2]

    def find(self, targets: np.ndarray) -> np.ndarray:
        """For each target in [0, total), the leaf where the prefix sum passes it."""
        u = np.asarray(targets, dtype=np.float64).copy()
        node = np.ones(u.shape, dtype=np.int64)
        for _ in range(self._leaves.bit_length() - 1):  # one step per tree level
            left = self._tree[2 * node]
            right = self._tree[2 * node + 1]
            # Rounding can push u past the left sum into an empty right subtree;
            # never step into a subtree that has no mass.
            go_right = (u >= left) & (right > 0)
            u -= np.where(go_right, left, 0.0)
            node = 2 * node + go_right
        return node - self._leaves

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n leaves drawn with probability proportional to priority (stratified)."""
        total = self.total
        if total <= 0:
            raise ValueError("cannot sample from a sum-tree with zero total priority")
        targets = (np.arange(n) + rng.random(n)) * (total / n)
        return self.find(np.minimum(targets, np.nextafter(total, 0)))
