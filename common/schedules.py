"""Exploration schedules."""

from __future__ import annotations


def apex_epsilon(index: int, count: int, base: float = 0.4, alpha: float = 7.0) -> float:
    """Ape-X's fixed per-actor epsilon: eps_i = base^(1 + alpha * i / (count - 1)).

    Actor 0 explores most (eps = base), the last least (base^(1 + alpha)).
    A single actor gets `base`.
    """
    if not 0 <= index < count:
        raise ValueError(f"actor index {index} outside 0..{count - 1}")
    if count == 1:
        return base
    return base ** (1.0 + alpha * index / (count - 1))


def linear_decay(step: int, start: float, end: float, decay_steps: int) -> float:
    """Linear decay from `start` to `end` over `decay_steps`, then constant (epsilon, learning rate)."""
    frac = min(max(step, 0) / decay_steps, 1.0)
    return start + frac * (end - start)
