"""Learner updates/s over Ray against a bare torch loop, side by side.

    python tests/bench/learner_bench.py [--seconds 10]

qfleet: the Learner of the default config as the default job hosts it (a
thread of this driver process, deploy/learner_host.py), sampling from a live
WireShard actor over Ray (100k items, prioritized, prefetch, priority
updates and weight publication included; no rate limiter, no collectors).
Bare: the same network, batch size, Adam, double-DQN target and gradient
clip in this process, one thread (the learner's setting), the bootstrap's
passes without autograd as the learner's, minibatches indexed from tensors
in memory. The Ray part runs 3 times, each between two bare runs; the median
ratio is reported.
Results go to docs/bench-results/learner.json.
"""

from __future__ import annotations

import copy
import dataclasses
import statistics
import time

import ray
import torch

from common.torch_qnet import QNetwork
from common_bench import default_job, filled_shard, save
from deploy.components import seed_of
from deploy.launch import ray_session
from deploy.learner_host import DriverLearner
from deploy.ray_clients import RayBatchSource, RayWeightsPublisher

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
        with torch.no_grad():  # the bootstrap without autograd, as the learner does
            next_online = online(next_obs[i])
            next_q = target(next_obs[i]).gather(1, next_online.argmax(1, keepdim=True)).squeeze(1)
        td_target = reward[i] + discount[i] * next_q
        loss = torch.nn.functional.smooth_l1_loss(q.gather(1, action[i][:, None]).squeeze(1), td_target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(online.parameters(), l.max_grad_norm, foreach=True)
        opt.step()

    updates, start = 0, time.perf_counter()
    while time.perf_counter() - start < WARMUP_S / 3:
        update()
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        update()
        updates += 1
        if updates % l.target_period == 0:
            target.load_state_dict(online.state_dict())
    return updates / (time.perf_counter() - start)


def qfleet_updates_per_s(config, info, spec, seconds: float) -> dict:
    r, l = config.replay, config.learner
    shard = filled_shard(dataclasses.replace(r, samples_per_insert=0.0), info.obs_shape, 100_000)
    source = RayBatchSource([shard], l.batch_size, l.batches_per_call, r.beta, l.prefetch, seed_of(config, "sampler"))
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
    bares, runs = [bare_updates_per_s(config, spec, seconds)], []
    with ray_session(None):
        for _ in range(REPEATS):
            runs.append(qfleet_updates_per_s(config, info, spec, seconds))
            bares.append(bare_updates_per_s(config, spec, seconds))
            print(f"qfleet {runs[-1]['updates_per_s']:.1f} updates/s, bare {bares[-2]:.1f} / {bares[-1]:.1f}", flush=True)
    ratios = [r["updates_per_s"] / ((before + after) / 2) for r, before, after in zip(runs, bares, bares[1:])]
    median_run = sorted(runs, key=lambda r: r["updates_per_s"])[REPEATS // 2]
    result = {
        "network": list(spec.hidden), "batch_size": config.learner.batch_size,
        "bare_updates_per_s": [round(b, 1) for b in bares],
        "qfleet_updates_per_s": [round(r["updates_per_s"], 1) for r in runs],
        "ratios": [round(r, 3) for r in ratios],
        "ratio": round(statistics.median(ratios), 3),
        "qfleet_timers_ms": median_run["timers_ms"],
    }
    path = save("learner", result)
    print(f"learner ratios {result['ratios']} (median {result['ratio']}) -> {path}")


if __name__ == "__main__":
    main()
