"""A resumed run keeps its history: the first solve (time, screening,
confirmation) and every confirmation travel in the checkpoint, and a later
session never rewrites them."""

import io
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from common import wire
from common.config import load
from deploy.job.monitor import Counters, RunMonitor
from deploy.rundir import checkpoint
from deploy.rundir.checkpoint import CheckpointError, RunState

PROGRESS = [{"env_steps": 1000, "episodes": 3, "rng": ""}]
LEARNER = wire.encode("learner_checkpoint", {"updates": 40})


def confirmed(version: int, screening: float, confirm: float, at: float) -> dict:
    """An evaluation result as actors/evaluator.py gives one, with its confirmation."""
    return {
        "policy_version": version,
        "mean_return": screening,
        "min_return": screening,
        "episodes": 20,
        "started": at - 1.0,
        "time": at,
        "solved": confirm >= 475,  # the evaluator's verdict: the confirmation decides
        "confirmation": {"policy_version": version, "mean_return": confirm, "min_return": confirm, "episodes": 100},
    }


def test_the_first_solve_survives_a_resume_and_a_later_solve(tmp_path):
    config = load(None, ["run.stop_on_target=false", "run.target_return=475"])
    t0 = time.time()
    first = RunMonitor(config, tmp_path, start_time=t0 - 10.0, stream=io.StringIO())
    first.counters = Counters(env_steps=90_000, updates=700)
    first.on_eval(confirmed(600, 480.0, 430.0, at=t0 - 6.0))  # screened, not confirmed
    first.on_eval(confirmed(700, 500.0, 490.0, at=t0 - 2.3))  # solved 7.7 s into the run
    solved = first.summary()
    assert solved["time_to_solve_s"] == pytest.approx(7.7, abs=0.01)
    checkpoint.write(tmp_path, LEARNER, RunState(40, PROGRESS, 10.0, first.best_eval, "run-a", first.history()))

    _, state = checkpoint.read(tmp_path, 1)
    second = RunMonitor(config, tmp_path, start_time=time.time(), stream=io.StringIO(), earlier_s=state.elapsed_s)
    second.resumed_from(state)
    second.counters = Counters(env_steps=200_000, updates=1500)
    second.on_eval(confirmed(1500, 500.0, 500.0, at=time.time()))  # solved again, later: not the run's solve
    summary = second.summary()
    assert summary["time_to_solve_s"] == solved["time_to_solve_s"]
    assert summary["solve"] == solved["solve"] and summary["solve"]["confirmation"]["mean_return"] == 490.0
    assert summary["env_steps"] == 90_000 and summary["learner_updates"] == 700  # counted at the solve
    assert [c["policy_version"] for c in summary["confirmations"]] == [600, 700, 1500]


def test_a_checkpoint_from_before_the_history_resumes_without_one(tmp_path):
    checkpoint.write(tmp_path, LEARNER, RunState(40, PROGRESS, 10.0, 12.0, "run-a"))
    body = wire.decode((tmp_path / "checkpoint" / "run.msgpack").read_bytes(), checkpoint.RUN_KIND)
    del body["history"]  # as a checkpoint written by an earlier qfleet
    (tmp_path / "checkpoint" / "run.msgpack").write_bytes(wire.encode(checkpoint.RUN_KIND, body))
    _, state = checkpoint.read(tmp_path, 1)
    assert state.history is None and state.best_eval_return == 12.0


@pytest.mark.parametrize(
    "history, message",
    [
        ({"solved_at": None}, "missing field 'confirmations'"),
        ({"solved_at": "yes", "confirmations": []}, "history.solved_at: expected"),
        (
            {"solved_at": {"time_s": -1.0, "eval_return": 1.0, "env_steps": 1, "updates": 1}, "confirmations": []},
            "time_s",
        ),
        (
            {
                "solved_at": {"time_s": 1.0, "eval_return": float("nan"), "env_steps": 1, "updates": 1},
                "confirmations": [],
            },
            "eval_return",
        ),
        ({"solved_at": None, "confirmations": [{"mean_return": float("inf")}]}, "confirmations.mean_return"),
    ],
)
def test_a_damaged_history_is_refused_by_name(tmp_path, history, message):
    checkpoint.write(tmp_path, LEARNER, RunState(40, PROGRESS, 10.0, None, "run-a", history))
    with pytest.raises(CheckpointError, match=message):
        checkpoint.read(tmp_path, 1)


def metrics_rows(path):
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except (OSError, ValueError):
        return []


def test_a_solved_run_stopped_with_sigterm_and_resumed_keeps_its_first_solve(tmp_path):
    """The whole path, --local: solved, SIGTERM (interrupted, resumable), resumed, its solve kept."""
    run = tmp_path / "run"
    args = ["--set", "run.stop_on_target=false", "--set", "run.target_return=150", "--set", "run.confirm_episodes=20"]
    qfleet = [sys.executable, "-m", "deploy.cli"]
    proc = subprocess.Popen(
        [*qfleet, "train", "--local", "--out", str(run), "--set", "run.max_wall_s=120", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 100
        while not any(r.get("charts/confirm_return", 0) >= 150 for r in metrics_rows(run / "metrics.jsonl")):
            assert proc.poll() is None and time.monotonic() < deadline, "no confirmed solve"
            time.sleep(0.2)
        os.kill(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=30) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    first = json.loads((run / "summary.json").read_text())
    assert first["status"] == "interrupted" and first["solved"]
    config = json.loads((run / "config.json").read_text())
    config["run"]["max_wall_s"] = first["total_wall_s"] + 3.0  # a short second session
    (run / "config.json").write_text(json.dumps(config))
    resumed = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "resume", "--local", str(run)], capture_output=True, text=True, timeout=120
    )
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    second = json.loads((run / "summary.json").read_text())
    assert second["resumed_at"]["updates"] > 0
    for key in ("time_to_solve_s", "solve", "env_steps", "learner_updates"):
        assert second[key] == first[key], key
    assert second["confirmations"][: len(first["confirmations"])] == first["confirmations"]
    assert f"solved in {first['time_to_solve_s']:.1f}s" in resumed.stderr


def interrupted_local_run(run, *overrides):
    """A --local run stopped before its first step: a checkpoint and (empty) replay snapshots, resumable."""
    from deploy.job.local import run_local
    from deploy.job.process.signals import StopRequest

    stop = StopRequest()
    stop.set("SIGTERM")
    run.mkdir()
    summary = run_local(load(None, ["replay.num_shards=2", *overrides]), run, time.time(), stop=stop)
    assert summary["status"] == "interrupted"


def test_a_resume_whose_config_no_longer_fits_its_snapshots_is_refused_before_it_starts(tmp_path, capsys):
    from deploy.cli.main import main
    from deploy.rundir.layout import SUMMARY_FILE, snapshot_name

    run = tmp_path / "run"
    interrupted_local_run(run)
    config = json.loads((run / "config.json").read_text())
    config["replay"]["capacity"] = 50_000
    (run / "config.json").write_text(json.dumps(config))
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != ".qfleet.lock"}
    capsys.readouterr()

    assert main(["resume", "--local", str(run)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "replay.capacity / replay.num_shards" in err and "--drop-replay" in err, err
    assert "hold 50000 items a shard, config.json gives 25,000 (50,000 over 2)" in err
    assert {
        p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != ".qfleet.lock"
    } == before  # nothing touched

    config["run"]["max_env_steps"] = 1  # the resumed run ends at once
    (run / "config.json").write_text(json.dumps(config))
    assert main(["resume", "--local", "--drop-replay", str(run)]) == 0
    assert "2 replay snapshot(s) removed" in capsys.readouterr().err
    assert json.loads((run / SUMMARY_FILE).read_text())["status"] == "finished"
    assert not (run / snapshot_name(1)).exists()


def test_snapshots_of_more_shards_than_the_config_has_are_named(tmp_path):
    from common.specs import env_info
    from deploy.rundir import checkpoint

    run = tmp_path / "run"
    interrupted_local_run(run)
    config = load(None, ["replay.num_shards=1", "replay.capacity=50000"])  # the same 50,000 a shard, one shard fewer
    (problem,) = checkpoint.snapshot_mismatches(str(run), config, env_info(config).obs)
    assert problem == "replay.num_shards: the snapshots are of 2 shards, config.json has 1"
    fits = load(None, ["replay.num_shards=2"])
    assert checkpoint.snapshot_mismatches(str(run), fits, env_info(fits).obs) == []
