"""The whole topology on a local Ray: it must learn, and weights must reach
everyone. The env is CartPole with a step that waits 2 ms off the CPU
(common/remote_env.py), the kind Ape-X's many collectors are for: eight
collectors fit these 2 cores because they spend their time waiting."""

import json
import time

from common.config import load
from deploy.job.ray.launch import run_ray

REMOTE = "deploy/configs/cartpole-remote.toml"


def test_eight_collectors_on_a_latency_bound_env_learn_and_all_get_weights(ray_local, tmp_path):
    # A random policy scores about 22; 150 over 20 greedy episodes means it learned.
    config = load(
        REMOTE,
        [
            "actors.num_collectors=8",
            "replay.num_shards=2",
            "env.kwargs.step_latency_ms=2",
            "run.target_return=150.0",
            "run.max_wall_s=150.0",
            "run.seed=1",
        ],
    )
    summary = run_ray(config, tmp_path, time.time())
    assert summary["solved"], f"did not learn: best eval {summary['best_eval_return']}"
    assert summary["final_eval_return"] >= 150.0
    assert summary["learner_updates"] > 0
    # Every collector stepped; summary.json's env_steps are those at the solve, the collectors' their totals.
    assert len(summary["collectors"]) == 8
    assert 0 < summary["env_steps"] <= sum(c["env_steps"] for c in summary["collectors"])
    # Weights reached every collector, repeatedly: versions advanced on each.
    for c in summary["collectors"]:
        assert c["env_steps"] > 0, c
        assert c["policy_version"] > 0, c
        assert c["weight_updates"] >= 3, c
    # The run directory holds what a user reads afterwards.
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["solved"] is True and on_disk["env_id"] == "qfleet/CartPoleRemote-v1"
    assert (tmp_path / "metrics.jsonl").read_text().count("\n") > 3
