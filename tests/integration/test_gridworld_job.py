"""The distributed learner converges to the exact Q* of the grid world."""

import time

from common.config import load
from deploy.launch import run_ray


def test_full_topology_reaches_exact_q_star(ray_local, tmp_path):
    config = load("deploy/configs/gridworld.toml", ["run.max_wall_s=120.0", "run.seed=3"])
    assert config.actors.num_collectors >= 2 and config.replay.num_shards >= 2
    summary = run_ray(config, tmp_path, time.time())
    assert summary["solved"], f"q_error {summary.get('q_error')}"
    assert summary["q_error"] < 0.05
    assert summary["policy_matches_optimal"] is True
