"""The job survives SIGKILLed collectors and replay shards, and stops with one line when it cannot."""

import json
import os
import signal
import sys
import threading
import time

import pytest
import ray

from common.config import load
from deploy.job.errors import InputError, JobError
from deploy.job.ray.launch import run_ray
from deploy.rundir.layout import snapshot_name
from replay.shard import ReplayShard

# For a test that must kill an actor mid-job: the job cannot end (solved) first.
TRAIN_ON = ["run.stop_on_target=false", "run.max_wall_s=30.0", "run.max_env_steps=1000000000"]


def start_job(tmp_path, overrides):
    config = load(None, ["run.target_return=200.0", "run.max_wall_s=150.0", *overrides])
    result = {}

    def target():
        result["summary"] = run_ray(config, tmp_path, time.time())

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return config, thread, result


def wait_for(predicate, timeout_s=90.0, what="condition"):
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        try:
            value = predicate()
        except (ValueError, ray.exceptions.RayError):
            value = None  # the actor does not exist yet, or is restarting
        if value:
            return value
        time.sleep(0.2)
    pytest.fail(f"timed out waiting for {what}")


def stats_when(actor, condition, *slot):
    """The actor's stats (a host's: its collector's in `slot`) if they satisfy `condition`, else None."""
    stats = ray.get(actor.stats.remote(*slot), timeout=5)
    return stats if condition(stats) else None


def test_killed_collector_comes_back_and_the_job_solves(ray_local, tmp_path):
    # Trained on for 30 s whatever its evaluations say: a lucky early one
    # would otherwise end the job before the kill.
    config, thread, result = start_job(
        tmp_path, ["actors.num_collectors=2", "run.seed=4", "run.target_return=475.0", *TRAIN_ON]
    )
    try:
        _check_collector_restart(thread, result)
    finally:
        thread.join(timeout=200)  # a failed check must not leave this job's named actors to the next test


def _check_collector_restart(thread, result):
    victim = wait_for(lambda: ray.get_actor("qfleet-collector-0"), what="collector 0")
    before = wait_for(lambda: stats_when(victim, lambda s: s["env_steps"] > 3000), what="collection")
    os.kill(before["pid"], signal.SIGKILL)  # not a polite call: the process dies
    after = wait_for(
        lambda: stats_when(victim, lambda s: s["pid"] != before["pid"] and s["policy_version"] > 0),
        what="the restarted collector to get weights",
    )
    assert after["policy_version"] >= before["policy_version"]  # it got the newest weights, not version 0
    thread.join(timeout=200)
    summary = result["summary"]
    assert summary["solved"] and summary["stop_reason"] == "max_wall_s", summary["best_eval_return"]
    c0 = summary["collectors"][0]
    assert c0["restarts"] == 1
    assert c0["env_steps"] > before["env_steps"]  # counts kept across the restart


def test_a_killed_host_of_two_collectors_brings_both_back_each_restart_counted_once(ray_local, tmp_path):
    # Four collectors, two a process (actors.collectors_per_process): killing the second host's process kills
    # collectors 2 and 3 together; Ray restarts it, and the driver gives each its loop and counters back.
    overrides = ["actors.num_collectors=4", "actors.collectors_per_process=2", *TRAIN_ON, "run.max_wall_s=15.0"]
    overrides.append("run.target_return=1e9")  # never solved: summary.json counts every step, not those at a solve
    _, thread, result = start_job(tmp_path, overrides)
    try:
        host = wait_for(lambda: ray.get_actor("qfleet-collectors-2-3"), what="the host of collectors 2 and 3")
        before = wait_for(lambda: stats_when(host, lambda s: s["env_steps"] > 3000, 1), what="collection")
        os.kill(before["pid"], signal.SIGKILL)
        wait_for(
            lambda: stats_when(host, lambda s: s["pid"] != before["pid"] and s["policy_version"] > 0, 1),
            what="the restarted host's collectors to get weights",
        )
    finally:
        thread.join(timeout=200)
    summary = result["summary"]
    assert summary["status"] == "finished" and summary["stop_reason"] == "max_wall_s"
    collectors = summary["collectors"]
    assert [c["restarts"] for c in collectors] == [0, 0, 1, 1]
    assert collectors[3]["env_steps"] > before["env_steps"]  # counts kept across the restart
    assert summary["env_steps"] == sum(c["env_steps"] for c in collectors)  # none lost or counted twice


def test_killed_shard_comes_back_with_its_snapshot(ray_local, tmp_path):
    config, thread, result = start_job(
        tmp_path,
        ["replay.num_shards=2", "run.snapshot_period_s=1.0", "run.seed=5", "run.target_return=475.0", *TRAIN_ON],
    )
    try:
        _check_shard_restart(tmp_path, config, thread, result)
    finally:
        thread.join(timeout=200)  # a failed check must not leave this job's named actors to the next test


def _check_shard_restart(tmp_path, config, thread, result):
    victim = wait_for(lambda: ray.get_actor("qfleet-shard-0"), what="shard 0")
    snapshot = tmp_path / snapshot_name(0)
    # A full shard and a snapshot written after it filled: while a shard is
    # still filling it can more than double between two snapshots.
    per_shard = config.replay.capacity // config.replay.num_shards
    wait_for(lambda: stats_when(victim, lambda s: s["size"] >= per_shard), what="a full shard")
    full_at = time.time()
    before = wait_for(
        lambda: stats_when(victim, lambda s: snapshot.exists() and snapshot.stat().st_mtime > full_at),
        what="a snapshot of the full shard",
    )
    os.kill(before["pid"], signal.SIGKILL)
    after = wait_for(lambda: stats_when(victim, lambda s: s["pid"] != before["pid"]), what="the restarted shard")
    # It came back with its latest snapshot's contents: written at most about
    # a second before the kill, so most of what it held then.
    assert after["restore_error"] is None
    assert before["size"] // 2 <= after["restored_items"] <= before["size"] + 4 * config.actors.chunk_size
    ReplayShard(config.replay, (4,), seed=0).restore(snapshot)  # the file on disk is a valid snapshot
    thread.join(timeout=200)
    summary = result["summary"]
    assert summary["solved"] and summary["stop_reason"] == "max_wall_s", summary["best_eval_return"]
    assert summary["shards"][0]["restarts"] == 1


def test_the_only_collector_killed_early_still_solves_to_500(ray_local, tmp_path):
    """Collector 0 is the only one, and hosts the evaluator. Killed as soon as
    it collects (the job cannot solve without it), its new process gets the newest weights from the publisher
    (the learner, starved by the rate limiter, publishes nothing new) and the
    evaluation resumes with it."""
    config, thread, result = start_job(tmp_path, ["run.seed=3", "run.target_return=500.0", "run.max_wall_s=200.0"])
    try:
        victim = wait_for(lambda: ray.get_actor("qfleet-collector-0"), what="collector 0")
        first = wait_for(lambda: stats_when(victim, lambda s: s["env_steps"] > 0), what="collection")
        os.kill(first["pid"], signal.SIGKILL)
        wait_for(
            lambda: stats_when(victim, lambda s: s["pid"] != first["pid"] and s["policy_version"] >= 0),
            60,
            what="the restarted collector to get weights",
        )
    finally:
        thread.join(timeout=220)
    summary = result["summary"]
    assert summary["solved"] and summary["final_eval_return"] == 500.0, summary["best_eval_return"]
    assert summary["collectors"][0]["restarts"] == 1


def run_job(tmp_path, overrides):
    return run_ray(load(None, ["run.max_wall_s=90.0", *overrides]), tmp_path, time.time())


def test_an_env_that_keeps_raising_stops_the_job_with_one_line(ray_local, tmp_path):
    with pytest.raises(JobError) as failed:
        run_job(tmp_path, ["env.id=tests.integration.flaky_envs:StepFails-v0", "actors.envs_per_collector=4"])
    message = str(failed.value)
    assert "\n" not in message
    assert "StepFails-v0" in message and "RuntimeError: the simulator crashed in step()" in message
    assert "4 times in a row" in message  # rebuilt 3 times first
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "failed" and "the simulator crashed" in summary["error"]


def test_a_collector_that_keeps_dying_is_a_failed_run_not_an_unsolved_one(ray_local, tmp_path):
    with pytest.raises(
        JobError, match=r"keeps dying: 5 restarts in a row, each after less than a chunk \(6144 env steps\)"
    ):
        run_job(tmp_path, ["env.id=tests.integration.flaky_envs:ProcessDies-v0", "actors.envs_per_collector=1"])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "failed" and not summary["solved"]


def test_an_env_module_the_workers_cannot_import_is_one_line_not_a_crash_loop(ray_local, tmp_path):
    module_dir = tmp_path / "only_in_the_driver"
    module_dir.mkdir()
    (module_dir / "driver_only_env.py").write_text(
        "import gymnasium as gym\n"
        "gym.register(id='DriverOnly-v0', entry_point='gymnasium.envs.classic_control:CartPoleEnv', max_episode_steps=500)\n"
    )
    sys.path.insert(0, str(module_dir))  # this process can import it; Ray's workers cannot
    try:
        began = time.time()
        with pytest.raises(InputError) as failed:
            run_job(tmp_path / "run", ["env.id=driver_only_env:DriverOnly-v0"])
        assert time.time() - began < 60
    finally:
        sys.path.remove(str(module_dir))
    message = str(failed.value)
    assert "\n" not in message and "cannot make its env in a Ray worker" in message
    assert "No module named 'driver_only_env'" in message
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["collectors"][0]["restarts"] == 0
