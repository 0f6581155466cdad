"""MinAtar's games ("MinAtar/Breakout-v1", the `minatar` extra): Gymnasium envs, registered when first asked for."""

from __future__ import annotations

import gymnasium as gym

from common.envs.family import EnvError, install
from common.envs.registry import GymnasiumFamily

PREFIX = "MinAtar/"
EXTRA = "minatar"  # pip install 'qfleet[minatar]'


class MinAtarFamily(GymnasiumFamily):
    name = "minatar"
    extra: str | None = EXTRA

    def owns(self, env_id: str) -> bool:
        return env_id.startswith(PREFIX)

    def registered_id(self, env_id: str) -> str:
        """MinAtar's ids register once minatar is imported and asked to (its gym
        module does not do it by itself under Gymnasium 1.x)."""
        if env_id not in gym.registry:
            try:
                import minatar.gym
            except ImportError:
                raise EnvError(f"env {env_id!r} needs MinAtar: {install(EXTRA)}") from None
            minatar.gym.register_envs()
        return env_id
