"""What an env family says about its envs (`EnvFamily`), and the families qfleet knows (`register_family`, `family_of`).

A family is a kind of env that needs its own handling: Gymnasium's registry
(the default, registry.py), Atari through ale-py's vector env (atari.py),
MinAtar (minatar.py), qfleet's own envs (qfleet.py). Everything that depends
on which kind an env is lives in its family's module; the rest of qfleet asks
`family_of(env_id)` and calls what the family says, never "is this Atari?".
A new family (EnvPool, Procgen, a test's toy) is one class and one call:

    class MyFamily(GymnasiumFamily):          # common/envs/registry.py: the defaults
        name = "mine"
        def owns(self, env_id): return env_id.startswith("Mine/")
    register_family(MyFamily())
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import gymnasium as gym

from common.config import EnvConfig
from common.mdp.exact import ExactModel
from common.spaces import SpaceError


class EnvError(SpaceError):
    """An env id that cannot be made or has spaces qfleet cannot learn."""


def install(extra: str) -> str:
    """What installs one of qfleet's extras."""
    return f"pip install 'qfleet[{extra}]'"


@runtime_checkable
class EnvFamily(Protocol):
    """How to make, play, cap and record one kind of env."""

    name: str  # one word, unique among the families ("atari")
    extra: str | None  # the qfleet extra that installs it (pip install 'qfleet[EXTRA]'); None: always installed
    observation_fps: float  # a video of its observation frames plays at this rate
    no_render: str | None  # why its envs give no rgb_array frames here (None: they may, Gymnasium's way)

    def owns(self, env_id: str) -> bool:
        """Whether env_id is one of this family's."""
        ...

    def make_one(self, env_id: str, kwargs: dict | None = None, render_mode: str | None = None) -> gym.Env:
        """One copy (a video's probe); EnvError in one line if it cannot be made."""
        ...

    def make_vec(self, env: EnvConfig, num_envs: int, evaluation: bool = False) -> gym.vector.VectorEnv:
        """The copies a collector (or, evaluation=True, an evaluator) steps together, next-step autoreset."""
        ...

    def make_copies(self, env: EnvConfig, num: int, render_mode: str | None = None) -> gym.vector.VectorEnv:
        """Copies stepped together, each reset by its own seed (reset_copies): an episode reproducible alone."""
        ...

    def reset_copies(self, vec: gym.vector.VectorEnv, seeds: list[int]) -> Any:
        """Reset make_copies' copy k with seeds[k] (consecutive); the observations."""
        ...

    def eval_cap(self, env_id: str) -> int:
        """The most steps one evaluation episode runs (the evaluator's and qfleet eval's)."""
        ...

    def render(self, vec: gym.vector.VectorEnv) -> Any:
        """Copy 0's rgb_array frame, of copies made with render_mode "rgb_array"."""
        ...

    def exact_model(self, env_id: str, kwargs: dict | None, gamma: float) -> ExactModel | None:
        """The env's exact model (Q* for gamma) where the family has one."""
        ...


# Asked newest first: the first registered, Gymnasium's registry, owns every id and answers last.
_FAMILIES: list[EnvFamily] = []


def register_family(family: EnvFamily) -> None:
    """Ask `family` about env ids before every family registered earlier; one
    of the same name is replaced where it stood (a module imported twice)."""
    if not isinstance(family, EnvFamily):
        missing = [name for name in _protocol_names() if not hasattr(family, name)]
        raise TypeError(f"{family!r} is not an EnvFamily: it lacks {', '.join(missing)}")
    for i, known in enumerate(_FAMILIES):
        if known.name == family.name:
            _FAMILIES[i] = family
            return
    _FAMILIES.append(family)


def family_of(env_id: str) -> EnvFamily:
    for family in reversed(_FAMILIES):
        if family.owns(env_id):
            return family
    raise EnvError(f"env {env_id!r}: no env family claims it")  # only before registry.py's default is registered


def families() -> list[str]:
    """The registered families' names, in the order they are asked."""
    return [family.name for family in reversed(_FAMILIES)]


def _protocol_names() -> list[str]:
    return sorted(set(EnvFamily.__annotations__) | {n for n in vars(EnvFamily) if not n.startswith("_")})
