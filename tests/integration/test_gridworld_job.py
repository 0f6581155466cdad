"""The distributed learner converges to the exact Q* of the grid world."""

import time

import pytest

from common.config import load
from deploy.job.ray.launch import run_ray


# The learner in the driver (an embedded Ray's default) and as an actor (a cluster's).
@pytest.mark.parametrize("host", ["driver", "actor"])
def test_full_topology_reaches_exact_q_star(ray_local, tmp_path, host):
    config = load("deploy/configs/gridworld.toml", ["run.max_wall_s=120.0", "run.seed=3"])
    assert config.actors.num_collectors >= 2 and config.replay.num_shards >= 2
    summary = run_ray(config, tmp_path, time.time(), learner_in_driver=host == "driver")
    assert summary["learner_host"] == host
    assert summary["solved"], f"q_error {summary.get('q_error')}"
    assert summary["q_error"] < 0.05
    assert summary["policy_matches_optimal"] is True
