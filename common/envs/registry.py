"""Gymnasium's registry, the default env family: any registered id, `module:Name-v0` or `module:Class`. More: docs/modules.md."""

from __future__ import annotations

import importlib
import re
from contextlib import contextmanager
from typing import Any

import gymnasium as gym
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from common.config import EnvConfig
from common.envs.family import EnvError, install
from common.mdp.exact import ExactModel

# An evaluation episode of an env without a time limit never runs longer than this.
MAX_EVAL_STEPS = 10_000
# Gymnasium's envs whose dependencies are one of qfleet's extras.
EXTRA_OF_DEPENDENCY = {"box2d": "box2d"}


def registered_id(env_id: str) -> str:
    """The registry id that env_id names, importing what it needs first.

    - "CartPole-v1": a registered id, as it is;
    - "pkg.module:Name-v0": pkg.module is imported (its import registers
      Name-v0, Gymnasium's own convention);
    - "pkg.module:ClassName": a gym.Env subclass (or any callable returning an
      env), registered here as "qfleet_entry/pkg.module.ClassName-v0".

    Every process that makes the env calls this, so a Ray worker imports and
    registers the same way the driver did. EnvError if the import fails."""
    if ":" not in env_id:
        return env_id
    module_name, _, name = env_id.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise EnvError(f"env {env_id!r}: cannot import its module ({type(e).__name__}: {e})") from None
    except Exception as e:  # noqa: BLE001 - the module's own code raised on import
        raise EnvError(f"env {env_id!r}: importing {module_name} raised {type(e).__name__}: {e}") from None
    if name in gym.registry:
        return name
    entry = getattr(module, name, None)
    if callable(entry) and not re.fullmatch(r".*-v\d+", name):
        # No ":" in the id: gymnasium.make would read it as module:name again.
        entry_id = f"qfleet_entry/{module_name}.{name}-v0"
        if entry_id not in gym.registry:
            gym.register(id=entry_id, entry_point=entry)
        return entry_id
    raise EnvError(
        f"env {env_id!r}: importing {module_name} registered no env {name!r}, and it has no env class of that name"
    )


def _dependency_error(env_id: str, e: gym.error.Error) -> EnvError:
    """Gymnasium's error, or, for a dependency an extra of ours installs, the extra to install."""
    if isinstance(e, gym.error.DependencyNotInstalled):
        for name, extra in EXTRA_OF_DEPENDENCY.items():
            if name in str(e).lower():
                return EnvError(f"env {env_id!r} needs {name}: {install(extra)}")
    return EnvError(f"env {env_id!r}: {e}")


@contextmanager
def _env_errors(env_id: str, other: str):
    """Every failure of making an env as one EnvError line; `other` words any
    other exception (its {kind} and {e}): the env's own constructor failed."""
    try:
        yield
    except EnvError:
        raise
    except gym.error.Error as e:
        raise _dependency_error(env_id, e) from None
    except TypeError as e:  # bad kwargs
        raise EnvError(f"env {env_id!r}: bad env.kwargs ({e})") from None
    except Exception as e:  # noqa: BLE001
        raise EnvError(f"env {env_id!r}: " + other.format(kind=type(e).__name__, e=e)) from None


class GymnasiumFamily:
    """Envs made by gymnasium.make and gymnasium.make_vec: the family of every
    id no other family claims, and the defaults other families override."""

    name = "gymnasium"
    extra: str | None = None
    observation_fps = 25.0
    no_render: str | None = None

    def owns(self, env_id: str) -> bool:
        return True

    def registered_id(self, env_id: str) -> str:
        """The registry id to make env_id by (registering it first where it must be)."""
        return registered_id(env_id)

    def make_one(self, env_id: str, kwargs: dict | None = None, render_mode: str | None = None) -> gym.Env:
        """gymnasium.make, with every failure of it as EnvError."""
        rendering: dict[str, Any] = {"render_mode": render_mode} if render_mode else {}
        with _env_errors(env_id, "its constructor raised {kind}: {e}"):
            return gym.make(self.registered_id(env_id), **(kwargs or {}), **rendering)

    def make_vec(self, env: EnvConfig, num_envs: int, evaluation: bool = False) -> gym.vector.VectorEnv:
        """gymnasium.make_vec: the env's native vector env where it has one
        (CartPole's steps 16 copies far faster than the sync wrapper), else
        the sync one; an evaluation's copies are the same."""
        with _env_errors(env.id, "cannot be made ({kind}: {e})"):
            name = self.registered_id(env.id)
            if gym.spec(name).vector_entry_point is not None:
                return gym.make_vec(name, num_envs, vectorization_mode="vector_entry_point", **env.kwargs)
            return gym.make_vec(
                name,
                num_envs,
                vectorization_mode="sync",
                vector_kwargs={"autoreset_mode": AutoresetMode.NEXT_STEP},
                **env.kwargs,
            )

    def make_copies(self, env: EnvConfig, num: int, render_mode: str | None = None) -> gym.vector.VectorEnv:
        """Single envs side by side, not make_vec's native vector env: CartPole's
        draws every copy's start from one generator, and an eval's episode must
        be reproducible alone (copy k is seeded by its own seed)."""
        made = [self.make_one(env.id, env.kwargs, render_mode) for _ in range(num)]  # EnvError here: one line
        return SyncVectorEnv([lambda e=e: e for e in made], autoreset_mode=AutoresetMode.NEXT_STEP)

    def reset_copies(self, vec: gym.vector.VectorEnv, seeds: list[int]) -> Any:
        return vec.reset(seed=list(seeds))[0]  # type: ignore[arg-type]  # a SyncVectorEnv takes one seed per copy

    def eval_cap(self, env_id: str) -> int:
        """The env's registered time limit, at most MAX_EVAL_STEPS (and that without one)."""
        limit = gym.spec(self.registered_id(env_id)).max_episode_steps
        return min(limit, MAX_EVAL_STEPS) if limit else MAX_EVAL_STEPS

    def render(self, vec: gym.vector.VectorEnv) -> Any:
        return vec.envs[0].render()  # type: ignore[attr-defined]  # make_copies' SyncVectorEnv

    def exact_model(self, env_id: str, kwargs: dict | None, gamma: float) -> ExactModel | None:
        return None
