"""From pixels: the distributed learner reaches the grid world's exact Q* from its pictures alone,
and a conv-net run checkpoints and resumes."""

import json
import subprocess
import sys
import threading
import time

import pytest

from common.config import load
from deploy.job.local import run_local
from deploy.job.process.signals import StopRequest
from deploy.job.ray.launch import run_ray
from deploy.rundir import checkpoint

PIXELS = "deploy/configs/gridworld-pixels.toml"


def test_the_pixel_grid_world_reaches_exact_q_star_on_ray(ray_local, tmp_path):
    config = load(
        PIXELS, ["run.seed=1"]
    )  # within the config's own budget (240 s; seed 1 took 162 s beside another job)
    summary = run_ray(config, tmp_path, time.time())
    assert summary["solved"], f"q_error {summary.get('q_error')}"
    assert summary["q_error"] < config.run.target_q_error and summary["policy_matches_optimal"] is True
    # Frames once: a 9x12 picture per transition, about 100 bytes and the keys, not two float32 vectors.
    assert summary["replay_bytes_per_transition"] < 250


@pytest.mark.parametrize("parallel_bootstrap", [False, True])
def test_a_conv_net_run_checkpoints_and_resumes(tmp_path, parallel_bootstrap):
    # A conv net's checkpoint and resume, not its learning: a smaller head and budget than the config's.
    # With learner.parallel_bootstrap (the MinAtar configs'), the checkpoints are taken while a batch is held
    # and its bootstrap runs in the learner's second thread.
    overrides = [
        "run.max_env_steps=80000",
        "run.target_q_error=1e-12",
        "run.checkpoint_period_s=0.5",
        "learner.hidden=[64]",
        f"learner.parallel_bootstrap={str(parallel_bootstrap).lower()}",
    ]
    stop = StopRequest()
    threading.Timer(3.0, stop.set).start()  # interrupted: a final checkpoint, then resume goes on
    config = load(PIXELS, overrides)
    first = run_local(config, tmp_path, time.time(), stop=stop)
    assert first["stop_reason"] == "interrupted"
    collectors = config.actors.num_collectors
    _, state = checkpoint.read(tmp_path, collectors)
    assert state.updates == first["learner_updates"] > 0
    resumed = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "resume", "--local", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["resumed_at"]["updates"] == state.updates and summary["stop_reason"] == "max_env_steps"
    _, after = checkpoint.read(tmp_path, collectors)
    assert after.updates > state.updates and after.run_id == state.run_id
