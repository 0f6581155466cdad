"""Atari through ale-py's AtariVectorEnv (the `atari` extra): the DQN preprocessing in C++. More: docs/modules.md."""

from __future__ import annotations

import re
import warnings
from typing import Any

import gymnasium as gym

from common.config import EnvConfig
from common.envs.family import EnvError, install
from common.envs.registry import GymnasiumFamily

DEFAULTS: dict[str, int | bool] = {
    "img_height": 84,
    "img_width": 84,
    "grayscale": True,
    "stack_num": 1,
    "frameskip": 4,
    "maxpool": True,
    "noop_max": 30,
    "reward_clipping": False,
    "use_fire_reset": True,
    "episodic_life": False,
    "num_threads": 1,
}
EXTRA = "atari"  # pip install 'qfleet[atari]': ale-py, its ROMs included
# An evaluation episode's cap: the vector env's own limit, 108,000 frames (30 minutes of play), in agent steps.
EVAL_STEPS = 27_000


def is_atari(env_id: str) -> bool:
    return env_id.startswith("ALE/") or bool(re.fullmatch(r"[A-Za-z]+NoFrameskip-v4", env_id))


def game_of(env_id: str) -> str:
    """ "ALE/SpaceInvaders-v5" -> "space_invaders" (the ROM name AtariVectorEnv takes)."""
    name = env_id.removeprefix("ALE/")
    name = re.sub(r"(NoFrameskip)?-v\d+$", "", name)
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def sticky_default(env_id: str) -> float:
    return 0.25 if env_id.endswith("-v5") else 0.0


def make_atari_vec(env: EnvConfig, num_envs: int, evaluation: bool = False) -> gym.vector.VectorEnv:
    """The AtariVectorEnv for an EnvConfig whose id is an Atari game."""
    try:
        from ale_py.vector_env import AtariVectorEnv
    except ImportError:
        raise EnvError(f"env {env.id!r} needs ale-py: {install(EXTRA)}") from None
    kwargs = {**DEFAULTS, "repeat_action_probability": sticky_default(env.id), **env.kwargs}
    if evaluation:
        kwargs["episodic_life"] = False  # an evaluation plays whole games
    if kwargs.get("stack_num", 1) != 1:
        raise EnvError(
            f"env {env.id!r}: stack frames with env.frame_stack, not env.kwargs.stack_num (replay stores each frame once)"
        )
    try:
        with warnings.catch_warnings():  # an unknown ROM is also warned of: the error below says it once
            warnings.filterwarnings("ignore", message="Rom .* not supported")
            return AtariVectorEnv(game_of(env.id), num_envs, **kwargs)
    except TypeError as e:
        raise EnvError(f"env {env.id!r}: bad env.kwargs for AtariVectorEnv ({e})") from None
    except Exception as e:  # noqa: BLE001 - ale-py raises RuntimeError for an unknown ROM
        raise EnvError(
            f"env {env.id!r}: ale-py cannot make game {game_of(env.id)!r} ({type(e).__name__}: {e})"
        ) from None


class AtariFamily(GymnasiumFamily):
    """Atari ids ("ALE/Pong-v5", "PongNoFrameskip-v4"): every copy, an evaluator's and
    qfleet eval's too, is ale-py's AtariVectorEnv (its preprocessing is the env)."""

    name = "atari"
    extra: str | None = EXTRA
    observation_fps = 15.0  # 60 Hz, 4 frames skipped
    no_render: str | None = "ale-py's AtariVectorEnv does not render"

    def owns(self, env_id: str) -> bool:
        return is_atari(env_id)

    def make_one(self, env_id: str, kwargs: dict | None = None, render_mode: str | None = None) -> gym.Env:
        raise EnvError(f"env {env_id!r}: Atari games are made as ale-py's AtariVectorEnv only (make_vec)")

    def make_vec(self, env: EnvConfig, num_envs: int, evaluation: bool = False) -> gym.vector.VectorEnv:
        return make_atari_vec(env, num_envs, evaluation)

    def make_copies(self, env: EnvConfig, num: int, render_mode: str | None = None) -> gym.vector.VectorEnv:
        return make_atari_vec(env, num, evaluation=True)  # it seeds copy k with seed + k: each reproducible alone

    def reset_copies(self, vec: gym.vector.VectorEnv, seeds: list[int]) -> Any:
        return vec.reset(seed=seeds[0])[0]  # consecutive seeds: ale-py seeds copy k with seeds[0] + k

    def eval_cap(self, env_id: str) -> int:
        return EVAL_STEPS
