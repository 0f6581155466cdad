"""Learner updates/s over Ray against a bare torch loop, side by side.

    python tests/bench/learner_bench.py [--seconds 10]

qfleet: the Learner of the default config as the default job hosts it (a
thread of this driver process, deploy/job/ray/learner_host.py), sampling from a live
WireShard actor over Ray (100k items, prioritized, prefetch, priority
updates and weight publication included; no rate limiter, no collectors).
Bare: the same network, batch size, Adam, double-DQN target and gradient
clip in this process, one thread (the learner's setting), written the usual
torch way (autograd, torch.optim.Adam, clip_grad_norm_; the bootstrap's
passes under no_grad), minibatches indexed from tensors in memory. The
issue's target is qfleet's rate over this one.
Same update: qfleet's Learner.step (its hand-written backward,
learner/backprop.py, and everything else a step does) on minibatches drawn
from arrays in memory, no Ray: qfleet over this isolates what sampling over
Ray costs, apart from the faster update.
The Ray part runs 3 times, each between two runs of each baseline; the
median ratios are reported.
Results go to docs/bench-results/learner.json.
"""

from __future__ import annotations

import copy
import dataclasses
import statistics
import time

import numpy as np
import ray
import torch
from common_bench import default_job, filled_shard, random_chunk, save

from common.batch import SampledBatch
from common.nets.torch_module import QNetwork
from deploy.job.components import seed_of
from deploy.job.ray.learner_host import DriverLearner
from deploy.job.ray.ray_clients import RayTransport, RayWeightsPublisher
from deploy.job.ray.ray_session import ray_session
from learner.learner import Learner
from replay.client import ShardedSource

WARMUP_S = 3.0
REPEATS = 3


def bare_updates_per_s(config, spec, seconds: float) -> float:
    torch.set_num_threads(1)
    l, n = config.learner, 100_000
    online, rng = QNetwork(spec), torch.Generator().manual_seed(0)
    target = copy.deepcopy(online).requires_grad_(False)
    opt = torch.optim.Adam(online.parameters(), lr=l.lr, fused=True)
    obs, next_obs = torch.randn(n, spec.obs_dim), torch.randn(n, spec.obs_dim)
    action = torch.randint(0, spec.num_actions, (n,))
    reward, discount = torch.rand(n), torch.full((n,), 0.97)

    def update() -> None:
        i = torch.randint(0, n, (l.batch_size,), generator=rng)
        q = online(obs[i])
        with torch.no_grad():  # the bootstrap without autograd
            next_online = online(next_obs[i])
            next_q = target(next_obs[i]).gather(1, next_online.argmax(1, keepdim=True)).squeeze(1)
        td_target = reward[i] + discount[i] * next_q
        loss = torch.nn.functional.smooth_l1_loss(q.gather(1, action[i][:, None]).squeeze(1), td_target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(online.parameters(), l.max_grad_norm, foreach=True)
        opt.step()
        updates[0] += 1
        if updates[0] % l.target_period == 0:
            target.load_state_dict(online.state_dict())

    updates = [0]
    return calls_per_s(update, seconds)


def calls_per_s(step, seconds: float) -> float:
    """step() called for WARMUP_S / 3 untimed, then for `seconds`: calls per second."""
    start = time.perf_counter()
    while time.perf_counter() - start < WARMUP_S / 3:
        step()
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        step()
        calls += 1
    return calls / (time.perf_counter() - start)


class MemorySource:
    """Uniform minibatches of random transitions held in this process (a BatchSource)."""

    def __init__(self, spec, batch_size: int, n: int = 100_000):
        rng = np.random.default_rng(0)
        self.batch_size, self._rng = batch_size, rng
        self.data = random_chunk(rng, n, (spec.obs_dim,))
        self._weights = np.ones(batch_size, np.float32)

    def sample(self) -> SampledBatch:
        keys = self._rng.integers(0, len(self.data.action), self.batch_size)
        return SampledBatch(shard=0, keys=keys, batch=self.data.take(keys), weights=self._weights)

    def update_priorities(self, sampled, priorities) -> None:
        pass


class NoPublisher:
    def publish(self, version, arrays) -> None:
        pass


def same_update_updates_per_s(config, spec, seconds: float) -> float:
    learner = Learner(config.learner, spec, MemorySource(spec, config.learner.batch_size), NoPublisher(), seed=0)
    return calls_per_s(learner.step, seconds)  # MemorySource always has a batch: one step, one update


def qfleet_updates_per_s(config, info, spec, seconds: float) -> dict:
    r, l = config.replay, config.learner
    shard = filled_shard(dataclasses.replace(r, samples_per_insert=0.0), info.obs_shape, 100_000)
    source = ShardedSource(
        RayTransport([shard]), l.batch_size, l.batches_per_call, r.beta, l.prefetch, seed_of(config, "sampler")
    )
    # As the default job hosts it: a thread of this (the driver's) process.
    learner = DriverLearner(l, spec, source, RayWeightsPublisher([]), seed_of(config, "learner"))
    learner.start()
    time.sleep(WARMUP_S)
    before = learner.stats()
    time.sleep(seconds)
    after = learner.stats()
    learner.check()
    learner.stop(5.0)
    ray.kill(shard)
    rate = (after["updates"] - before["updates"]) / (after["time"] - before["time"])
    return {"updates_per_s": rate, "timers_ms": {k: round(v, 3) for k, v in after.items() if k.startswith("timers/")}}


def main() -> None:
    seconds, config, info, spec = default_job(8.0)
    # REPEATS Ray runs, each between two bare runs (this machine drifts by
    # tens of percent over minutes); each ratio uses its neighbours' mean.
    bares, sames, runs = (
        [bare_updates_per_s(config, spec, seconds)],
        [same_update_updates_per_s(config, spec, seconds)],
        [],
    )
    with ray_session(None):
        for _ in range(REPEATS):
            runs.append(qfleet_updates_per_s(config, info, spec, seconds))
            bares.append(bare_updates_per_s(config, spec, seconds))
            sames.append(same_update_updates_per_s(config, spec, seconds))
            print(
                f"qfleet {runs[-1]['updates_per_s']:.1f} updates/s, bare {bares[-2]:.1f} / {bares[-1]:.1f}, "
                f"same update {sames[-2]:.1f} / {sames[-1]:.1f}",
                flush=True,
            )

    def ratios_to(baseline: list[float]) -> list[float]:
        return [r["updates_per_s"] / ((before + after) / 2) for r, before, after in zip(runs, baseline, baseline[1:])]

    ratios, same_ratios = ratios_to(bares), ratios_to(sames)
    median_run = sorted(runs, key=lambda r: r["updates_per_s"])[REPEATS // 2]
    result = {
        "network": list(spec.hidden),
        "batch_size": config.learner.batch_size,
        "bare_updates_per_s": [round(b, 1) for b in bares],
        "qfleet_updates_per_s": [round(r["updates_per_s"], 1) for r in runs],
        "ratios": [round(r, 3) for r in ratios],
        "ratio": round(statistics.median(ratios), 3),
        "same_update_updates_per_s": [round(v, 1) for v in sames],
        "same_update_ratios": [round(r, 3) for r in same_ratios],
        "same_update_ratio": round(statistics.median(same_ratios), 3),
        "qfleet_timers_ms": median_run["timers_ms"],
    }
    path = save("learner", result)
    print(
        f"learner ratios {result['ratios']} (median {result['ratio']}); against the same update in memory "
        f"{result['same_update_ratios']} (median {result['same_update_ratio']}) -> {path}"
    )


if __name__ == "__main__":
    main()
