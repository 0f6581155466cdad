"""Constructors shared by the Ray job and --local mode.

Each component gets its own config section (never the whole config) and a
seed derived from the run seed.
"""

from __future__ import annotations

from common.config import Config
from common.envs import QFLEET_ENVS, EnvInfo, flat_obs_dim, inspect_env
from common.mdp.gridworld import ExactModel, exact_model
from common.qnet import NetSpec
from common.seeding import derive_seed


def env_info(config: Config) -> EnvInfo:
    return inspect_env(config.env.id, config.env.kwargs)


def net_spec(config: Config, info: EnvInfo) -> NetSpec:
    return NetSpec(
        obs_dim=flat_obs_dim(info),
        num_actions=info.num_actions,
        hidden=tuple(config.learner.hidden),
        dueling=config.learner.dueling,
    )


def exact_model_of(config: Config) -> ExactModel | None:
    """The env's exact model (Q* for its discount), for qfleet's tabular envs; else None."""
    if config.env.id not in QFLEET_ENVS:
        return None
    return exact_model(config.env.id, config.env.kwargs, config.actors.gamma)


def seed_of(config: Config, component: str, index: int = 0) -> int:
    return derive_seed(config.run.seed, component, index)
