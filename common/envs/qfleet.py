"""qfleet's own envs: the course's grid world (and its pixel picture), the chain, and a latency-bound CartPole.

The tabular worlds (common/mdp/gridworld.py) know their exact model, so a
run on them reports Q's distance to Q*; `qfleet/CartPoleRemote-v1`
(common/remote_env.py) is CartPole-v1 with a step that waits, as a remote
simulator's does. All register in Gymnasium's registry when common.envs is
imported (their entry points load lazily), and play as any registered env."""

from __future__ import annotations

import gymnasium as gym

from common.envs.registry import GymnasiumFamily
from common.mdp.exact import ExactModel

# The tabular worlds' ids.
QFLEET_ENVS = {
    "qfleet/GridWorld-v0": "common.mdp.gridworld:GridWorldEnv",
    "qfleet/GridWorldPixels-v0": "common.mdp.gridworld:GridWorldPixelsEnv",
    "qfleet/Chain-v0": "common.mdp.gridworld:ChainEnv",
}
# CartPole-v1 with a step that waits, as a remote simulator's does (common/remote_env.py).
REMOTE_CARTPOLE = "qfleet/CartPoleRemote-v1"


def register_qfleet_envs() -> None:
    for env_id, entry_point in QFLEET_ENVS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=100)
    if REMOTE_CARTPOLE not in gym.registry:
        gym.register(
            id=REMOTE_CARTPOLE,
            entry_point="common.remote_env:RemoteCartPoleEnv",
            vector_entry_point="common.remote_env:remote_cartpole_vec",
            max_episode_steps=500,
            reward_threshold=475.0,
        )


def exact_model(env_id: str, kwargs: dict | None, gamma: float) -> ExactModel:
    """The exact model of a registered qfleet env (`qfleet/GridWorld-v0`, `qfleet/Chain-v0`).

    Raises ValueError for an env without one (e.g. CartPole-v1).
    """
    from common.mdp.gridworld import WorldEnv

    env = gym.make(env_id, **(kwargs or {}))
    try:
        inner = env.unwrapped
        if not isinstance(inner, WorldEnv):
            raise ValueError(f"env {env_id!r} has no exact model (only qfleet's tabular envs do)")
        return inner.exact_model(gamma)
    finally:
        env.close()


class QfleetFamily(GymnasiumFamily):
    name = "qfleet"

    def owns(self, env_id: str) -> bool:
        return env_id in QFLEET_ENVS or env_id == REMOTE_CARTPOLE

    def exact_model(self, env_id: str, kwargs: dict | None, gamma: float) -> ExactModel | None:
        return exact_model(env_id, kwargs, gamma) if env_id in QFLEET_ENVS else None


register_qfleet_envs()
