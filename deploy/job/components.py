"""What both runners build a job from (`Assembly`: each component's
constructor arguments), and what the job may take of this machine's memory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import psutil

from common.config import Config, ConfigError
from common.envs import EnvInfo, family_of
from common.interfaces import BatchSource, WeightsPublisher
from common.nets import NetSpec
from common.seeding import derive_seed
from common.specs import env_info, net_spec
from replay.shard import FRAME_SLACK


@dataclass(frozen=True)
class Assembly:
    """A job's components as constructor arguments, worked out once from the
    config: the Ray runner (topology.py) makes them as actors, --local
    (local.py) as objects in its own process, from these same arguments.
    Each component gets its own config section and a seed derived from the
    run's."""

    config: Config
    info: EnvInfo
    spec: NetSpec
    run_id: str | None = None

    @classmethod
    def of(cls, config: Config, run_id: str | None = None) -> Assembly:
        info = env_info(config)
        return cls(config, info, net_spec(config, info), run_id)

    def seed(self, component: str, index: int = 0) -> int:
        return seed_of(self.config, component, index)

    def shard(self, j: int) -> dict[str, Any]:
        """ReplayShard's arguments (WireShard's, less its snapshot path)."""
        return {
            "config": self.config.replay,
            "obs": self.info.obs,
            "seed": self.seed("shard", j),
            "num_actions": self.info.num_actions,
            "run_id": self.run_id,
        }

    def collector(self, i: int) -> dict[str, Any]:
        """Collector i's arguments."""
        c = self.config
        return {
            "env": c.env,
            "config": c.actors,
            "spec": self.spec,
            "index": i,
            "seed": self.seed("collector", i),
            "compression": c.replay.compression,
        }

    def evaluation(self, period_s: float = 0.0) -> dict[str, Any]:
        """The Evaluator's arguments after env and spec: its episodes, the
        epsilon of the run's measure (run.eval_epsilon: screenings,
        confirmations, the solve and the kept best policy play at it), seed,
        period (0: evaluate when called, as --local does), the env's exact model
        (Q* for its discount) where qfleet has one, the solve criterion and
        confirmation, and how many evaluations play at once (run.*)."""
        r, env = self.config.run, self.config.env
        exact = family_of(env.id).exact_model(env.id, env.kwargs, self.config.actors.gamma)
        return {
            "episodes": r.eval_episodes,
            "epsilon": r.eval_epsilon,
            "seed": self.seed("evaluator"),
            "period_s": period_s,
            "exact": exact,
            "target_return": r.target_return,
            "target_q_error": r.target_q_error,
            "confirm_episodes": r.confirm_episodes,
            "confirm_best": r.confirm_best,
            "concurrency": r.eval_concurrency,
            "early_confirmation": r.early_confirmation,
        }

    def sampler(self) -> dict[str, Any]:
        """The learner's draws from the sharded replay (ShardedSource's and LocalReplay's arguments)."""
        l = self.config.learner
        return {
            "batch_size": l.batch_size,
            "batches_per_call": l.batches_per_call,
            "beta": self.config.replay.beta,
            "seed": self.seed("sampler"),
        }

    def learner(self, source: BatchSource, publisher: WeightsPublisher) -> dict[str, Any]:
        """The Learner's arguments, given where its batches come from and its weights go."""
        return {
            "config": self.config.learner,
            "spec": self.spec,
            "source": source,
            "publisher": publisher,
            "seed": self.seed("learner"),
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


# What one Ray worker process of a job holds, measured here (summed RSS): a
# vector env's collector or a shard about 110 MB (64 collectors and 8 shards
# were 7.9 GB), one that imports torch (an image env's collector) about 330 MB;
# Ray's own processes and the driver with its learner about 900 MB together.
WORKER_MB, TORCH_WORKER_MB, BASE_MB = 110, 330, 900
# More worker processes than this per core and the job is said to be
# oversubscribed (fine for envs that wait, as a remote simulator does).
PROCESSES_PER_CORE = 4


def process_estimate(config: Config, info: EnvInfo) -> tuple[int, float]:
    """(worker processes, MB they and the driver's Ray will hold, the replay
    aside) of an embedded job."""
    collectors, shards = config.actors.num_collectors, config.replay.num_shards
    per_collector = TORCH_WORKER_MB if info.obs.is_image else WORKER_MB
    return collectors + shards, BASE_MB + collectors * per_collector + shards * WORKER_MB


def check_process_budget(config: Config, info: EnvInfo) -> str | None:
    """ConfigError when the job's processes would not fit this machine's
    available memory (with the replay's share); a warning line when they
    outnumber its cores several times over; None when neither."""
    processes, mb = process_estimate(config, info)
    replay = config.replay.capacity * replay_bytes_per_item(info) / 2**20
    available = psutil.virtual_memory().available / 2**20
    cores = psutil.cpu_count() or 1
    what = (
        f"{config.actors.num_collectors} collectors and {config.replay.num_shards} shards are {processes} "
        f"worker processes (about {mb / 1024:,.1f} GiB with Ray's own and the learner)"
    )
    if mb + replay > available:
        raise ConfigError(
            f"actors.num_collectors: {what}, with the replay's {replay / 1024:,.1f} GiB more than this machine's "
            f"available {available / 1024:,.1f} GiB; use fewer collectors (more env copies each: "
            "actors.envs_per_collector) or shards"
        )
    if processes > PROCESSES_PER_CORE * cores:
        return (
            f"qfleet: warning: {what} on {cores} cores: fine for envs that wait (a remote simulator), "
            "slow for envs that compute; more env copies per collector cost less"
        )
    return None
