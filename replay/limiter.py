"""A samples-per-insert rate limiter (the idea of Reverb's RateLimiter).

Below `min_size` items, inserts are free and sampling waits. From then on the
limiter keeps the number of items sampled close to `samples_per_insert` times
the number inserted: `deficit = inserted * spi - sampled` must stay within
[-tolerance, +tolerance]. An insert is refused while the deficit is above
+tolerance (collectors are ahead: they wait), a sample while taking it would
push the deficit below -tolerance (the learner is ahead: it waits). Since
tolerance >= one sample request, one of the two is always allowed.
samples_per_insert = 0 turns the limit off.
"""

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

    def can_insert(self, size: int) -> bool:
        if self.samples_per_insert == 0 or size < self.min_size:
            return True
        return self.deficit <= self.tolerance

    def can_sample(self, n: int, size: int) -> bool:
        if size < self.min_size:
            return False
        if self.samples_per_insert == 0:
            return True
        return self.deficit - n >= -self.tolerance

    def record_insert(self, n: int, size_before: int) -> None:
        # Only the items beyond min_size count: the warm-up fill is free.
        self.inserted += max(0, size_before + n - max(self.min_size, size_before))

    def record_sample(self, n: int) -> None:
        self.sampled += n

    def reset(self) -> None:
        """Forget the balance (after a restore: old counts must not block anyone)."""
        self.inserted = 0
        self.sampled = 0
