"""What Collector and Evaluator share: the newest weights, and ε-greedy actions (qfleet eval's too). More: docs/modules.md."""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np

from common import wire
from common.nets import NetSpec, QFunction, make_inference


class WeightsInbox:
    """Holds the newest wire-encoded weights until the owner's loop takes them.

    put() may be called from another thread (a Ray actor's second thread);
    take() decodes and returns a network only for a version newer than the
    last one taken.
    """

    def __init__(self, spec: NetSpec, noise: np.random.Generator | None = None):
        self.spec = spec
        self._noise = noise  # a noisy network's (spec.noisy): a collector acts with noise from it, an evaluator without
        self.version = -1
        self.payload: bytes | None = None
        self._pending: bytes | None = None
        self._lock = threading.Lock()
        self.arrived = threading.Event()  # set by the first put()

    def put(self, payload: bytes) -> None:
        with self._lock:
            self._pending = payload
        self.arrived.set()

    def take(self) -> QFunction | None:
        with self._lock:
            payload, self._pending = self._pending, None
            if payload is None:
                return None
            version, arrays = wire.decode_weights(payload)
            if version <= self.version:
                return None
            self.version = version  # under the lock: a rewind() in between is not undone
        net = make_inference(self.spec, arrays, self._noise)
        self.payload = payload  # the wire form of the version taken: an evaluator hands it on to be kept
        return net

    def rewind(self) -> None:
        """Take the next version whatever its number: a learner restored from
        its checkpoint publishes versions lower than the one held."""
        with self._lock:
            self.version = -1
            self._pending = None


class WeightsConsumer:
    """set_weights(), rewind_weights() and `version` over the owner's `_inbox`;
    the owner's loop takes the newest weights from it when it can use them."""

    _inbox: WeightsInbox

    def set_weights(self, payload: bytes) -> None:
        """Queue a wire-encoded weight snapshot; safe to call from another thread."""
        self._inbox.put(payload)

    def rewind_weights(self) -> None:
        """Accept the next weights whatever their version (a restored learner's are lower)."""
        self._inbox.rewind()

    @property
    def version(self) -> int:
        """The weights version this consumer acts with (-1 before the first)."""
        return self._inbox.version


def epsilon_greedy(
    q: np.ndarray,
    epsilon: float | np.ndarray,
    rng: np.random.Generator | Sequence[np.random.Generator | None],
    active: np.ndarray | None = None,
) -> np.ndarray:
    """argmax of each row of q, replaced by a uniform action with probability
    epsilon (one for all rows, or one per row): the evaluator's, qfleet eval's
    and a saved Policy's choice.

    rng is one generator for all rows (two draws per row per call, whatever
    `active` says), or one per row (None: that row acts greedily), each drawn
    only for the rows `active` names: an episode's exploration then comes from
    its own generator, and is the same whatever the copies beside it do.
    Rows outside `active` (finished episodes) act greedily."""
    action = q.argmax(axis=1)
    if np.ndim(epsilon) == 0 and epsilon <= 0:
        return action
    if isinstance(rng, np.random.Generator):
        # One draw for both decisions: this runs every env step of an evaluation.
        u = rng.random((2, len(q)))
        uniform = (u[1] * q.shape[1]).astype(action.dtype)  # floor(U * A): uniform over 0..A-1
        explore = u[0] < epsilon
    else:
        uniform, explore = np.zeros_like(action), np.zeros(len(q), dtype=bool)
        eps = np.broadcast_to(epsilon, (len(q),))
        for k in range(len(q)) if active is None else np.flatnonzero(active):
            g = rng[int(k)]
            if g is not None and g.random() < eps[k]:
                explore[k], uniform[k] = True, g.integers(q.shape[1])
    if active is not None:
        explore &= active
    return np.where(explore, uniform, action)


class BlockExplorer:
    """ε-greedy over a collector's copies, given their greedy actions; the
    uniforms and random actions are drawn `block` steps at a time from `rng`.

        explore = BlockExplorer(num_envs, num_actions, rng)
        action = explore(greedy, epsilon)   # epsilon: one for all, or one per copy
        explore.redraw()                    # after rng's state was replaced
    """

    def __init__(self, num_envs: int, num_actions: int, rng: np.random.Generator, block: int = 64):
        self.num_envs, self.num_actions, self.rng, self.block = num_envs, num_actions, rng, block
        self.redraw()

    def redraw(self) -> None:
        """Drop the draws not used yet: the next call draws a block from rng as it is now."""
        self._next = self.block

    def __call__(self, greedy: np.ndarray, epsilon: float | np.ndarray) -> np.ndarray:
        if self._next == self.block:
            self._u = self.rng.random((self.block, self.num_envs))
            self._uniform = self.rng.integers(0, self.num_actions, (self.block, self.num_envs))
            self._next = 0
        k = self._next
        self._next = k + 1
        return np.where(self._u[k] < epsilon, self._uniform[k], greedy)
