"""Replay storage: sum-tree, ring storage, rate limiter, ReplayShard. No torch here."""
