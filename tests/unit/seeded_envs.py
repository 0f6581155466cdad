"""An env whose return is a function of its reset seed, for the evaluator's tests.

`env.id = "tests.unit.seeded_envs:SeededReturn-v0"`: one step per episode,
reward 10 when the copy was reset with a seed below `pass_below`, else 0
(`action_reward` for action 1). So a test chooses which evaluations (the
screening one's seeds, the confirmation's) reach a target of 10, and what
a policy that plays action 1 scores on the others.
"""

import threading

import gymnasium as gym
import numpy as np


class SeededReturn(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def __init__(self, pass_below: int = 0, action_reward: float = 0.0):
        self.pass_below, self.action_reward = pass_below, action_reward
        self._reward = 0.0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._reward = 10.0 if seed is not None and seed < self.pass_below else 0.0
        return np.zeros(4, np.float32), {}

    def step(self, action):
        reward = self._reward or (self.action_reward if action == 1 else 0.0)
        return np.zeros(4, np.float32), reward, True, False, {}


if "SeededReturn-v0" not in gym.registry:
    gym.register(id="SeededReturn-v0", entry_point=f"{__name__}:SeededReturn", max_episode_steps=10)


# Barriers that SeededReturn copies reset with a named seed wait at: a test
# shows that evaluations play at once (each one's first copy waits until all
# have reached the barrier; played one after another they break it).
MEETINGS: dict[int, threading.Barrier] = {}


class MeetingReturn(SeededReturn):
    """SeededReturn whose reset with a seed in MEETINGS waits at that seed's barrier first."""

    def reset(self, *, seed=None, options=None):
        if seed in MEETINGS:
            MEETINGS[seed].wait()
        return super().reset(seed=seed, options=options)


if "MeetingReturn-v0" not in gym.registry:
    gym.register(id="MeetingReturn-v0", entry_point=f"{__name__}:MeetingReturn", max_episode_steps=10)
