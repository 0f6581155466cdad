"""What Collector and Evaluator share: the newest weights, and ε-greedy actions."""

from __future__ import annotations

import threading

import numpy as np

from common import wire
from common.qnet import NetSpec, NumpyQNetwork


class WeightsInbox:
    """Holds the newest wire-encoded weights until the owner's loop takes them.

    put() may be called from another thread (a Ray actor's second thread);
    take() decodes and returns a network only for a version newer than the
    last one taken.
    """

    def __init__(self, spec: NetSpec):
        self.spec = spec
        self.version = -1
        self._pending: bytes | None = None
        self._lock = threading.Lock()
        self.arrived = threading.Event()  # set by the first put()

    def put(self, payload: bytes) -> None:
        with self._lock:
            self._pending = payload
        self.arrived.set()

    def take(self) -> NumpyQNetwork | None:
        with self._lock:
            payload, self._pending = self._pending, None
        if payload is None:
            return None
        version, arrays = wire.decode_weights(payload)
        if version <= self.version:
            return None
        net = NumpyQNetwork(self.spec, arrays)
        self.version = version
        return net


def epsilon_greedy(q: np.ndarray, epsilon: float | np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """argmax of each row of q, replaced by a uniform action with probability
    epsilon (one for all rows, or one per row)."""
    action = q.argmax(axis=1)
    if np.ndim(epsilon) == 0 and epsilon <= 0:
        return action
    # One draw for both decisions: this runs every env step of every collector.
    u = rng.random((2, len(q)))
    uniform = (u[1] * q.shape[1]).astype(action.dtype)  # floor(U * A): uniform over 0..A-1
    return np.where(u[0] < epsilon, uniform, action)
