"""n-step transition assembly for K env copies stepped together.

Each copy keeps a window of its last (up to) n steps. Once a window is full,
its oldest step becomes a transition whose next_obs is the observation n steps
later and whose discount is gamma^n. When an episode ends every pending step
is emitted at once: bootstrapping from the final observation with
gamma^(steps left) when it was truncated, and with discount 0 when it
terminated. Terminated and truncated are never merged.

The initial priority (Ape-X) is |R + discount * max_a Q(next_obs) - Q(obs, a)|
from the collector's own network.
"""

from __future__ import annotations

import numpy as np

# Columns of what `add` emits, matching TransitionBatch minus nothing.
Emitted = dict[str, np.ndarray]


class NStepAssembler:
    def __init__(self, num_envs: int, obs_shape: tuple[int, ...], n: int, gamma: float):
        self.num_envs, self.n, self.gamma = num_envs, n, gamma
        self._powers = gamma ** np.arange(n + 1, dtype=np.float64)  # gamma^0 .. gamma^n
        self._obs = np.zeros((n, num_envs, *obs_shape), dtype=np.float32)
        self._action = np.zeros((n, num_envs), dtype=np.int64)
        self._reward = np.zeros((n, num_envs), dtype=np.float64)
        self._q_taken = np.zeros((n, num_envs), dtype=np.float64)
        self._version = np.zeros((n, num_envs), dtype=np.int64)
        self._head = np.zeros(num_envs, dtype=np.int64)  # slot the next step goes to
        self._count = np.zeros(num_envs, dtype=np.int64)  # steps pending in the window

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
    ) -> Emitted | None:
        """Record one step of every copy; return the transitions it completes.

        active[k] is False for a copy whose step was Gymnasium's autoreset step
        (it only started a new episode: nothing to record). next_value is
        max_a Q(next_obs) for the priority; for an ended copy next_obs is the
        episode's final observation.
        """
        envs = np.flatnonzero(active)
        slots = self._head[envs]
        self._obs[slots, envs] = obs[envs]
        self._action[slots, envs] = action[envs]
        self._reward[slots, envs] = reward[envs]
        self._q_taken[slots, envs] = q_taken[envs]
        self._version[slots, envs] = version
        self._head[envs] = (slots + 1) % self.n
        self._count[envs] += 1

        ended = active & (terminated | truncated)
        full = active & ~ended & (self._count == self.n)
        parts = []
        if full.any():
            parts.append(self._emit_full(np.flatnonzero(full), next_obs, next_value))
        for k in np.flatnonzero(ended):
            parts.append(self._emit_episode_end(int(k), bool(terminated[k]), next_obs[k], next_value[k]))
        if not parts:
            return None
        return {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}

    def _emit_full(self, envs: np.ndarray, next_obs: np.ndarray, next_value: np.ndarray) -> Emitted:
        oldest = self._head[envs]  # the window is full, so the oldest slot is the head
        chrono = (oldest[None, :] + np.arange(self.n)[:, None]) % self.n  # (n, E)
        returns = self._powers[: self.n] @ self._reward[chrono, envs[None, :]]
        discount = np.full(len(envs), self._powers[self.n])
        self._count[envs] -= 1
        return self._pack(oldest, envs, returns, discount, next_obs[envs], next_value[envs])

    def _emit_episode_end(self, k: int, terminated: bool, final_obs: np.ndarray, final_value: float) -> Emitted:
        c = int(self._count[k])
        starts = (self._head[k] - c + np.arange(c)) % self.n  # oldest first
        rewards = self._reward[(starts[0] + np.arange(c)) % self.n, k]  # chronological
        steps_left = c - np.arange(c)  # steps from each start to the end
        returns = np.array([self._powers[:m] @ rewards[c - m :] for m in steps_left])
        discount = np.zeros(c) if terminated else self._powers[steps_left]
        self._count[k] = 0
        envs = np.full(c, k)
        return self._pack(starts, envs, returns, discount, np.repeat(final_obs[None], c, 0), np.full(c, final_value))

    def _pack(self, slots, envs, returns, discount, next_obs, next_value) -> Emitted:
        td = returns + discount * next_value - self._q_taken[slots, envs]
        return {
            "obs": self._obs[slots, envs],
            "action": self._action[slots, envs],
            "reward": returns.astype(np.float32),
            "next_obs": np.asarray(next_obs, dtype=np.float32),
            "discount": discount.astype(np.float32),
            "priority": np.abs(td).astype(np.float32),
            "policy_version": self._version[slots, envs],
        }
