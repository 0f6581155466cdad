"""Pong from pixels on this CPU: collection against a bare loop, and what a budget run reports.

    python tests/bench/pong_bench.py [--budget-s 120]

1. Collection: one Collector of deploy/configs/pong.toml (8 AtariVectorEnv
   copies, 4 stacked frames, Nature CNN inference in one torch thread,
   n-step assembly, lz4 frames, chunks over Ray) into a live shard, against
   a bare loop of the same vector env and the same torch forward pass in
   this process, alternating in slices (collection_bench.collection_ratio).
2. `qfleet train deploy/configs/pong.toml --set run.max_wall_s=BUDGET`, with
   lz4 frames and without: env steps/s, replay bytes per stored transition,
   the process tree's peak memory, and that it exits 0 at its budget.
Results go to docs/bench-results/pong.json.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

import torch
from collection_bench import collection_ratio
from common_bench import run_job, save

from common.config import load
from common.nets.torch_module import QNetwork, weights_of
from common.specs import env_info, net_spec
from deploy.job.ray.ray_session import ray_session

CONFIG = Path(__file__).resolve().parents[2] / "deploy" / "configs" / "pong.toml"


def budget_run(budget_s: float, compression: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        summary, samples = run_job(
            Path(tmp),
            [f"run.max_wall_s={budget_s}", f"replay.compression={compression}"],
            config=CONFIG,
            sample_every_s=1.0,
        )
    return {
        "compression": compression,
        "stop_reason": summary["stop_reason"],
        "status": summary["status"],
        "wall_s": round(summary["wall_s"], 1),
        "env_steps": summary["env_steps"],
        "learner_updates": summary["learner_updates"],
        "env_steps_per_s": round(summary["env_steps_per_s"], 1),
        "updates_per_s": round(summary["updates_per_s"], 2),
        "replay_items": sum(s["size"] for s in summary["shards"]),
        "replay_bytes_per_transition": round(summary["replay_bytes_per_transition"] or 0, 1),
        "peak_rss_mb": round(max(rss for _, rss, _ in samples), 1),
        "peak_pss_mb": round(max(pss for _, _, pss in samples), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--budget-s", type=float, default=120.0)
    args = parser.parse_args()
    config = load(CONFIG)
    info = env_info(config)
    spec = net_spec(config, info)
    torch.manual_seed(0)
    arrays = weights_of(QNetwork(spec))
    with ray_session(None):
        ratios = [collection_ratio(config, info, spec, arrays, rounds=4, slice_s=2.0) for _ in range(3)]
    runs = [budget_run(args.budget_s, "lz4"), budget_run(args.budget_s / 2, "none")]
    result = {
        "config": "deploy/configs/pong.toml",
        "collection": ratios,
        "collection_ratio": statistics.median(r["ratio"] for r in ratios),
        "budget_runs": runs,
    }
    path = save("pong", result)
    print(f"Pong collection ratio {result['collection_ratio']} ({[r['ratio'] for r in ratios]}); runs {runs} -> {path}")


if __name__ == "__main__":
    main()
