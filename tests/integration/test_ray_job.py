"""The whole topology on a local Ray: it must learn, and weights must reach everyone."""

import json
import time

from common.config import load
from deploy.job.launch import run_ray


def test_full_topology_learns_cartpole(ray_local, tmp_path):
    # A random policy scores about 22; 200 over 20 greedy episodes means it learned.
    config = load(
        None,
        [
            "actors.num_collectors=2",
            "replay.num_shards=2",
            "run.target_return=200.0",
            "run.max_wall_s=150.0",
            "run.seed=1",
        ],
    )
    summary = run_ray(config, tmp_path, time.time())
    assert summary["solved"], f"did not learn: best eval {summary['best_eval_return']}"
    assert summary["final_eval_return"] >= 200.0
    assert summary["learner_updates"] > 0 and summary["env_steps"] > 0
    # Weights reached every collector, repeatedly: versions advanced on each.
    assert len(summary["collectors"]) == 2
    for c in summary["collectors"]:
        assert c["policy_version"] > 0, c
        assert c["weight_updates"] >= 3, c
    # The run directory holds what a user reads afterwards.
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["solved"] is True and on_disk["env_id"] == "CartPole-v1"
    assert (tmp_path / "metrics.jsonl").read_text().count("\n") > 3
