"""n-step transition assembly for K env copies stepped together. More: docs/modules.md."""

from __future__ import annotations

import numpy as np
from numpy.typing import DTypeLike, NDArray

# Columns of what drain() returns: those of TransitionBatch.
Emitted = dict[str, np.ndarray]
# A window of steps at every buffered start: (discounted reward sums, 1.0 where no episode ended inside, length).
Window = tuple[NDArray[np.float64], NDArray[np.float64], int]


class NStepAssembler:
    def __init__(
        self,
        num_envs: int,
        obs_shape: tuple[int, ...],
        n: int,
        gamma: float,
        buffer_steps: int = 64,
        obs_dtype: DTypeLike = np.float32,
    ):
        """obs_shape / obs_dtype: what one step records as its observation: the
        observation itself (a float32 vector), or, for images, the (stack,)
        int64 ids of the frames it is made of (actors/observations.py)."""
        self.num_envs, self.n, self.gamma = num_envs, n, gamma
        self._powers = gamma ** np.arange(n + 1, dtype=np.float64)  # gamma^0 .. gamma^n
        rows = max(buffer_steps, n) + n
        E = num_envs
        self._obs = np.zeros((rows, E, *obs_shape), dtype=obs_dtype)
        self._next_obs = np.zeros((rows, E, *obs_shape), dtype=obs_dtype)
        self._action = np.zeros((rows, E), dtype=np.int64)
        self._reward = np.zeros((rows, E), dtype=np.float64)
        self._q_taken = np.zeros((rows, E), dtype=np.float64)
        self._next_value = np.zeros((rows, E), dtype=np.float64)
        self._terminated = np.zeros((rows, E), dtype=bool)
        self._ended = np.zeros((rows, E), dtype=bool)  # terminated or truncated, on an active step
        self._open = np.zeros((rows, E), dtype=bool)  # a recorded step not yet emitted as a start
        self._version = np.zeros(rows, dtype=np.int64)
        self._columns = [
            self._obs,
            self._next_obs,
            self._action,
            self._reward,
            self._q_taken,
            self._next_value,
            self._terminated,
            self._ended,
            self._open,
            self._version,
        ]
        self._t = 0  # rows in use
        self._early: list[Emitted] = []  # drained when the buffer filled between drain() calls

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        next_obs: np.ndarray,
        q_taken: np.ndarray,
        next_value: np.ndarray,
        version: int,
        active: np.ndarray,
    ) -> np.ndarray:
        """Record one step of every copy; returns which copies' episodes ended
        (active and terminated or truncated), for the caller's bookkeeping.

        active[k] is False for a copy whose step was Gymnasium's autoreset step
        (it only started a new episode: nothing to record). next_value is
        max_a Q(next_obs) for the priority; for an ended copy next_obs is the
        episode's final observation.
        """
        if self._t == len(self._version):
            emitted = self._assemble()
            if emitted is not None:
                self._early.append(emitted)
        t = self._t
        self._obs[t] = obs
        self._next_obs[t] = next_obs
        self._action[t] = action
        self._reward[t] = reward
        self._q_taken[t] = q_taken
        self._next_value[t] = next_value
        self._terminated[t] = terminated
        ended = self._ended[t]
        np.logical_and(active, terminated | truncated, out=ended)
        self._open[t] = active
        self._version[t] = version
        self._t += 1
        return ended.copy()  # the row is reused once drained

    def buffered_refs(self) -> list[np.ndarray]:
        """The observations (or frame ids) of the steps still buffered, and of
        the transitions assembled early and not drained yet."""
        early = [part[name] for part in self._early for name in ("obs", "next_obs")]
        return [self._obs[: self._t], self._next_obs[: self._t], *early]

    def clear(self) -> None:
        """Forget every recorded step (the env was rebuilt: its episodes are gone)."""
        self._t = 0
        self._early = []

    def drain(self) -> Emitted | None:
        """Every transition whose window is complete and not yet returned."""
        parts = [p for p in (*self._early, self._assemble()) if p is not None]
        self._early = []
        if not parts:
            return None
        if len(parts) == 1:
            return parts[0]
        return {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}

    def _window_returns(self, T: int) -> np.ndarray:
        """The discounted reward sum of the n-step window starting at each
        buffered step (rows, copies), cut after the episode's end.

        Built by doubling, not by summing n terms per transition: a window of
        a + b steps is one of a steps plus gamma^a times one of b steps that
        starts a steps later, if no episode ended in the first a. Windows of
        1, 2, 4, ... steps are combined along n's binary digits, in array ops
        over the whole buffer: about log2(n) passes instead of n (at n = 20 the
        drain cost half as much). Rows past the buffer count as zero reward;
        only windows whose value does not reach them are used.
        """
        reward = self._reward[:T]
        goes_on = (~self._ended[:T]).astype(np.float64)  # the episode continues after this step
        part: Window = (reward, goes_on, 1)  # a window of 2^k steps: (sums, no end inside, length)
        total: Window | None = None
        n = self.n
        while True:
            if n & 1:
                total = part if total is None else self._joined(total, part, T)
            n >>= 1
            if not n:
                assert total is not None  # n >= 1: its highest bit, just taken, set it
                return total[0]
            part = self._joined(part, part, T)

    def _joined(self, first: Window, then: Window, T: int) -> Window:
        """The window `first` followed by the window `then` (see _window_returns)."""
        (r1, c1, a), (r2, c2, b) = first, then
        r, c = r1.copy(), c1.copy()
        if a < T:
            r[: T - a] += self._powers[a] * c1[: T - a] * r2[a:]
            c[: T - a] *= c2[a:]
        return r, c, a + b

    def _assemble(self) -> Emitted | None:
        T, n = self._t, self.n
        if T == 0:
            return None
        step = np.arange(T)[:, None]
        last = step + n - 1  # a window's last step if the episode goes on
        # The first episode end at or after each step (T + n: none buffered yet).
        next_end = np.minimum.accumulate(np.where(self._ended[:T], step, T + n)[::-1], axis=0)[::-1]
        ends_inside = next_end <= last
        complete = self._open[:T] & (ends_inside | (last < T))
        ts, es = np.nonzero(complete)
        if len(ts):
            stop = np.where(ends_inside, next_end, last)[ts, es]  # the window's last step
            m = stop - ts + 1  # its length
            returns = self._window_returns(T)[ts, es]
            discount = np.where(ends_inside[ts, es] & self._terminated[stop, es], 0.0, self._powers[m])
            next_value = self._next_value[stop, es]
            td = returns + discount * next_value - self._q_taken[ts, es]
            emitted = {
                "obs": self._obs[ts, es],
                "action": self._action[ts, es],
                "reward": returns.astype(np.float32),
                "next_obs": self._next_obs[stop, es],
                "discount": discount.astype(np.float32),
                "priority": np.abs(td).astype(np.float32),
                "policy_version": self._version[ts],
            }
            self._open[ts, es] = False
        else:
            emitted = None
        # Open windows start in the last n-1 steps: keep those rows, drop the rest.
        keep = min(n - 1, T)
        if keep:
            for column in self._columns:
                column[:keep] = column[T - keep : T]  # NumPy handles the overlap
        self._t = keep
        return emitted
