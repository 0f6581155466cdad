"""--local mode: every component in this one process, without Ray.

The same classes as the Ray job, stepped in turn by one loop: each collector
offers a chunk to the replay (kept and offered again while the rate limiter
says wait), then the learner updates until the replay asks for more data, and
every `local_eval_every` updates the evaluator runs. Nothing depends on wall
time except the time budget, so a fixed seed gives the same run.
"""

from __future__ import annotations

from pathlib import Path

from actors.collector import Collector
from actors.evaluator import Evaluator
from common import wire
from common.config import Config
from deploy.components import env_info, exact_model_of, net_spec, seed_of
from deploy.monitor import Counters, RunMonitor
from deploy.signals import graceful_stop
from learner.learner import Learner
from replay.client import LocalReplay
from replay.shard import ReplayShard

# Updates the learner may take in one turn of the loop before collectors go again.
MAX_UPDATES_PER_TURN = 64


class LocalPublisher:
    """Encodes each weights version once and hands it to every consumer."""

    def __init__(self, consumers: list):
        self.consumers = consumers

    def publish(self, version: int, weights: dict) -> None:
        payload = wire.encode_weights(version, weights)
        for consumer in self.consumers:
            consumer.set_weights(payload)


def build_local(config: Config):
    info = env_info(config)
    spec = net_spec(config, info)
    shards = [ReplayShard(config.replay, info.obs_shape, seed_of(config, "shard", j)) for j in range(config.replay.num_shards)]
    replay = LocalReplay(
        shards, config.learner.batch_size, config.learner.batches_per_call, config.replay.beta, seed_of(config, "sampler")
    )
    collectors = [
        Collector(config.env, config.actors, spec, i, seed_of(config, "collector", i))
        for i in range(config.actors.num_collectors)
    ]
    evaluator = Evaluator(
        config.env, spec, config.run.eval_episodes, config.run.eval_epsilon, seed_of(config, "evaluator"),
        exact=exact_model_of(config),
    )
    learner = Learner(config.learner, spec, replay, LocalPublisher([*collectors, evaluator]), seed_of(config, "learner"))
    return collectors, replay, learner, evaluator


def run_local(config: Config, out_dir: Path, start_time: float) -> dict:
    collectors, replay, learner, evaluator = build_local(config)
    monitor = RunMonitor(config, out_dir, start_time)
    learner.publish()  # version 0 reaches every collector before the first step
    with graceful_stop() as interrupted:
        _loop(config, collectors, replay, learner, evaluator, monitor, interrupted)
    return monitor.finish()


def _loop(config, collectors, replay, learner, evaluator, monitor, interrupted) -> None:
    pending = [None] * len(collectors)
    last_eval_at = 0
    while monitor.should_stop(interrupted.is_set()) is None:
        for i, collector in enumerate(collectors):
            if pending[i] is None:
                pending[i] = collector.collect()
            if replay.insert(pending[i]):
                pending[i] = None
        for _ in range(MAX_UPDATES_PER_TURN):
            if learner.step() is None:
                break
        if learner.updates - last_eval_at >= config.run.local_eval_every:
            last_eval_at = learner.updates
            monitor.on_eval(evaluator.evaluate())
        monitor.tick(
            Counters(
                env_steps=sum(c.env_steps for c in collectors),
                updates=learner.updates,
                replay_size=replay.size(),
                policy_lag=learner.updates - min(c.version for c in collectors),
            )
        )
