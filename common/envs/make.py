"""What qfleet makes of a config's env, whatever its family: the vector env
(next-step autoreset), eval copies, an evaluation's step cap, the spaces
(`inspect_env`), the reset seed. More: docs/modules.md."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
from gymnasium.vector import AutoresetMode

from common.config import EnvConfig
from common.envs.family import EnvError, family_of
from common.spaces import ObsSpec, obs_spec_of


def make_vec(env: EnvConfig, num_envs: int, evaluation: bool = False) -> gym.vector.VectorEnv:
    """`num_envs` copies stepped together, with next-step autoreset, as the
    env's family makes them; EnvError (one line) if they cannot be made here
    (a worker that cannot import the env's module, say). evaluation=True
    makes the copies an evaluator plays (Atari's: whole games, no end of
    episode at a lost life)."""
    vec = family_of(env.id).make_vec(env, num_envs, evaluation)
    mode = vec.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
    if mode != AutoresetMode.NEXT_STEP:
        raise EnvError(f"env {env.id!r}: vector env autoreset mode {mode} is not next-step")
    return vec


def make_one(env_id: str, kwargs: dict | None = None, render_mode: str | None = None) -> gym.Env:
    """One copy of the env, every failure as EnvError."""
    return family_of(env_id).make_one(env_id, kwargs, render_mode)


def make_copies(env: EnvConfig, num: int, render_mode: str | None = None) -> gym.vector.VectorEnv:
    """`num` copies stepped together, next-step autoreset, each reset by its
    own seed (reset_copies): qfleet eval's, whose episodes are reproducible alone."""
    return family_of(env.id).make_copies(env, num, render_mode)


def reset_copies(vec: gym.vector.VectorEnv, env: EnvConfig, seeds: list[int]) -> Any:
    """Reset make_copies' copy k with seeds[k] (consecutive seeds); their observations."""
    return family_of(env.id).reset_copies(vec, seeds)


def eval_step_cap(env_id: str) -> int:
    """The most steps one evaluation episode runs, the evaluator's and qfleet eval's: the family's say."""
    return family_of(env_id).eval_cap(env_id)


def env_seed(seed: int) -> int:
    """A run's 32-bit seed as a reset seed every vector env takes: ale-py's
    seeds its copies with seed, seed + 1, ... as C ints."""
    return int(seed) % (2**31 - 2**20)


@dataclass(frozen=True)
class EnvInfo:
    obs: ObsSpec
    num_actions: int

    @property
    def obs_shape(self) -> tuple[int, ...]:
        """One observation as the network sees it."""
        return self.obs.obs_shape


def obs_spec_for(env: EnvConfig, obs_space: gym.Space) -> ObsSpec:
    """The ObsSpec of an env's (single) observation space, with its config's stacking and layout."""
    return obs_spec_of(obs_space, env.frame_stack, env.image_layout, env.id)


def _spaces_info(env: EnvConfig, obs_space: gym.Space, act_space: gym.Space) -> EnvInfo:
    if not isinstance(act_space, gym.spaces.Discrete):
        raise EnvError(
            f"env {env.id!r}: action space {act_space} is not Discrete; Q-learning needs a finite set of actions"
        )
    return EnvInfo(obs=obs_spec_for(env, obs_space), num_actions=int(act_space.n))


def inspect_env(env: EnvConfig) -> EnvInfo:
    """Make the env as a collector will (one copy) to read its spaces; raise
    EnvError for anything unusable.

    Called before Ray starts, so every failure is one line: an unknown id, a
    `module:Env-v0` whose module does not import, a missing extra (Atari,
    MinAtar), bad kwargs, a space qfleet cannot learn, an env whose
    constructor or reset() raises."""
    vec = make_vec(env, 1)
    try:
        info = _spaces_info(env, vec.single_observation_space, vec.single_action_space)
        try:
            vec.reset(seed=0)
        except Exception as e:  # noqa: BLE001 - the env's own code: one line, not its traceback
            raise EnvError(f"env {env.id!r}: reset() raised {type(e).__name__}: {e}") from None
        return info
    finally:
        vec.close()
