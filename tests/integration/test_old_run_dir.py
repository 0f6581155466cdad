"""A run directory written by the code before deploy/ was split into rooms
(commit d6ed1af, made by tests/data/make-run-d6ed1af.sh: `qfleet train
deploy/configs/gridworld.toml --local` with a small replay, interrupted
after its first checkpoint) still resumes and evaluates: the on-disk
formats did not move with the code."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

OLD_RUN = Path(__file__).resolve().parents[1] / "data" / "run-d6ed1af"


def qfleet(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "deploy.cli", *args], capture_output=True, text=True, timeout=240, check=False
    )


def test_a_run_directory_of_the_code_before_the_move_resumes_and_evaluates(tmp_path):
    run = tmp_path / "run"
    shutil.copytree(OLD_RUN, run)
    before = json.loads((run / "summary.json").read_text())
    assert before["status"] == "interrupted"

    resumed = qfleet("resume", str(run), "--local")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    after = json.loads((run / "summary.json").read_text())
    assert after["status"] == "finished" and after["env_steps"] > before["env_steps"]
    # The replay snapshot was read back: the shard's insert counter goes on from the old run's.
    assert after["shards"][0]["inserted"] > before["shards"][0]["inserted"] >= 2048

    played = qfleet("eval", str(run), "--episodes", "3", "--json")
    assert played.returncode == 0, played.stderr[-2000:]
    result = json.loads(played.stdout)
    assert result["env_id"] == "qfleet/GridWorld-v0" and len(result["returns"]) == 3
