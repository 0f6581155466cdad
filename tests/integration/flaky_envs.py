"""Envs that fail on purpose, for the reliability tests.

Used as `env.id = "tests.integration.flaky_envs:StepFails-v0"`: Gymnasium
imports this module (in the driver and in every Ray worker, whose working
directory is the repository root) and the import registers the ids.
"""

import os

import gymnasium as gym
from gymnasium.envs.classic_control import CartPoleEnv


class StepFails(CartPoleEnv):
    """CartPole whose step() raises after `after` steps (every time it is rebuilt)."""

    def __init__(self, after: int = 50, **kwargs):
        super().__init__(**kwargs)
        self._left = after

    def step(self, action):
        self._left -= 1
        if self._left < 0:
            raise RuntimeError("the simulator crashed")
        return super().step(action)


class ProcessDies(CartPoleEnv):
    """CartPole whose step() kills its process (a native crash, say) after `after` steps."""

    def __init__(self, after: int = 20, **kwargs):
        super().__init__(**kwargs)
        self._left = after

    def step(self, action):
        self._left -= 1
        if self._left < 0:
            os._exit(134)
        return super().step(action)


for name, cls in (("StepFails-v0", StepFails), ("ProcessDies-v0", ProcessDies)):
    if name not in gym.registry:
        gym.register(id=name, entry_point=f"{__name__}:{cls.__name__}", max_episode_steps=500)
