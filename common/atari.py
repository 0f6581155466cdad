"""Atari through ale-py's AtariVectorEnv (the `atari` extra): the DQN preprocessing in C++. More: docs/modules.md."""

from __future__ import annotations

import re
import warnings

from common.errors import RefusedInput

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


class AtariError(RefusedInput):
    """An Atari id that cannot be made (no ale-py, an unknown game, bad kwargs)."""


def is_atari(env_id: str) -> bool:
    return env_id.startswith("ALE/") or bool(re.fullmatch(r"[A-Za-z]+NoFrameskip-v4", env_id))


def game_of(env_id: str) -> str:
    """ "ALE/SpaceInvaders-v5" -> "space_invaders" (the ROM name AtariVectorEnv takes)."""
    name = env_id.removeprefix("ALE/")
    name = re.sub(r"(NoFrameskip)?-v\d+$", "", name)
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def sticky_default(env_id: str) -> float:
    return 0.25 if env_id.endswith("-v5") else 0.0


def make_atari_vec(env, num_envs: int, evaluation: bool = False):
    """The AtariVectorEnv for an EnvConfig whose id is an Atari game."""
    try:
        from ale_py.vector_env import AtariVectorEnv
    except ImportError:
        raise AtariError(f"env {env.id!r} needs ale-py: pip install 'qfleet[atari]'") from None
    kwargs = {**DEFAULTS, "repeat_action_probability": sticky_default(env.id), **env.kwargs}
    if evaluation:
        kwargs["episodic_life"] = False  # an evaluation plays whole games
    if kwargs.get("stack_num", 1) != 1:
        raise AtariError(
            f"env {env.id!r}: stack frames with env.frame_stack, not env.kwargs.stack_num (replay stores each frame once)"
        )
    try:
        with warnings.catch_warnings():  # an unknown ROM is also warned of: the error below says it once
            warnings.filterwarnings("ignore", message="Rom .* not supported")
            return AtariVectorEnv(game_of(env.id), num_envs, **kwargs)
    except TypeError as e:
        raise AtariError(f"env {env.id!r}: bad env.kwargs for AtariVectorEnv ({e})") from None
    except Exception as e:  # noqa: BLE001 - ale-py raises RuntimeError for an unknown ROM
        raise AtariError(
            f"env {env.id!r}: ale-py cannot make game {game_of(env.id)!r} ({type(e).__name__}: {e})"
        ) from None
