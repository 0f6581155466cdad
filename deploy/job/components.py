"""Constructors shared by the Ray job and --local mode.

Each component gets its own config section (never the whole config) and a
seed derived from the run seed.
"""

from __future__ import annotations

import math

import numpy as np
import psutil

from common.config import Config, ConfigError
from common.envs import QFLEET_ENVS, EnvInfo, exact_model
from common.mdp.exact import ExactModel
from common.seeding import derive_seed
from common.specs import net_spec
from replay.shard import FRAME_SLACK


def exact_model_of(config: Config) -> ExactModel | None:
    """The env's exact model (Q* for its discount), for qfleet's tabular envs; else None."""
    if config.env.id not in QFLEET_ENVS:
        return None
    return exact_model(config.env.id, config.env.kwargs, config.actors.gamma)


def confirmation_of(config: Config) -> dict:
    """The Evaluator's solve criterion and confirmation, from run.*."""
    r = config.run
    return {
        "target_return": r.target_return,
        "target_q_error": r.target_q_error,
        "confirm_episodes": r.confirm_episodes,
    }


def seed_of(config: Config, component: str, index: int = 0) -> int:
    return derive_seed(config.run.seed, component, index)


# Of the memory this machine has available, what the replay may plan to take.
REPLAY_MEMORY_SHARE = 0.8


def replay_bytes_per_item(info: EnvInfo) -> int:
    """What one stored transition costs a shard at most: obs and next_obs
    (float32 vectors), or for images one frame uncompressed (the frame ring
    holds 10% more) and the keys of two stacks; action and version (int64),
    reward, discount, priority (float32), and two float64 sum-tree nodes."""
    scalars = 8 + 8 + 3 * 4 + 16
    if info.obs.is_image:
        return int((1 + FRAME_SLACK) * info.obs.frame_nbytes) + 2 * 8 * info.obs.stack + scalars
    return 2 * 4 * int(np.prod(info.obs_shape)) + scalars


def network_bytes(config: Config, info: EnvInfo) -> int:
    """What the Q-network's copies take at most: float32 parameters in the
    learner (online, target, gradients, Adam's two moments) and in the
    checkpoint it encodes (four arrays each), and one inference copy and one
    weights payload per collector and for the evaluator."""
    return 4 * network_parameters(config, info) * (5 + 4 + 2 * (config.actors.num_collectors + 1))


def network_parameters(config: Config, info: EnvInfo) -> int:
    return sum(math.prod(shape) for shape in net_spec(config, info).shapes().values())


def check_fits_memory(config: Config, info: EnvInfo) -> None:
    """ConfigError when the replay (capacity x bytes per transition) and the
    network's copies would not fit in this machine's available memory: a run
    that started would be killed, or never make an update. For processes on
    this machine (an embedded Ray, --local); on a cluster their nodes' memory
    is what counts."""
    replay = config.replay.capacity * replay_bytes_per_item(info)
    network = network_bytes(config, info)
    available = psutil.virtual_memory().available
    share = f"{REPLAY_MEMORY_SHARE:.0%} of this machine's available memory ({available / 2**30:,.1f} GiB)"
    if network > REPLAY_MEMORY_SHARE * available:
        raise ConfigError(
            f"learner.hidden: a network of {network_parameters(config, info):,} parameters needs {network / 2**30:,.1f} GiB for its copies "
            f"(learner, target, Adam, checkpoint, collectors), more than {share}; use smaller layers"
        )
    if replay + network > REPLAY_MEMORY_SHARE * available:
        raise ConfigError(
            f"replay.capacity: {config.replay.capacity:,} transitions of {replay_bytes_per_item(info):,} bytes need "
            f"{replay / 2**30:,.1f} GiB, with the network's {network / 2**30:,.1f} GiB more than {share}; "
            f"lower replay.capacity"
        )
