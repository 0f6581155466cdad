"""A samples-per-insert rate limiter (the idea of Reverb's RateLimiter). More: docs/modules.md."""

from __future__ import annotations


class RateLimiter:
    def __init__(self, samples_per_insert: float, tolerance: float, min_size: int):
        self.samples_per_insert = samples_per_insert
        self.tolerance = tolerance
        self.min_size = min_size
        self.inserted = 0  # items inserted since min_size was reached
        self.sampled = 0

    @property
    def deficit(self) -> float:
        return self.inserted * self.samples_per_insert - self.sampled

    def _counted(self, n: int, size_before: int) -> int:
        # Only the items beyond min_size count: the warm-up fill is free.
        return max(0, size_before + n - max(self.min_size, size_before))

    def can_insert(self, n: int, size: int) -> bool:
        # Below min_size no one can sample, so nothing could ever bring the
        # deficit down: the fill is always let in (it overshoots by at most
        # one chunk's items beyond min_size).
        if self.samples_per_insert == 0 or size < self.min_size:
            return True
        return self.deficit + self._counted(n, size) * self.samples_per_insert <= self.tolerance

    def can_sample(self, n: int, size: int) -> bool:
        if size < self.min_size:
            return False
        if self.samples_per_insert == 0:
            return True
        return self.deficit - n >= -self.tolerance

    def record_insert(self, n: int, size_before: int) -> None:
        self.inserted += self._counted(n, size_before)

    def record_sample(self, n: int) -> None:
        self.sampled += n

    def reset(self) -> None:
        """Forget the balance (after a restore: old counts must not block anyone)."""
        self.inserted = 0
        self.sampled = 0
