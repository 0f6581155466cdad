"""Ctrl-C stops a job cleanly; a SIGKILLed driver's run resumes where it stopped."""

import json
import os
import signal
import subprocess
import sys
import time

from waiting import wait_until

from common import wire
from deploy.rundir.session import session_leftovers


def start_train(run_dir, *overrides):
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "train",
            "--out",
            str(run_dir),
            *sum((["--set", o] for o in overrides), []),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def checkpoint_counters(run_dir):
    path = run_dir / "checkpoint" / "run.msgpack"
    if not path.exists():
        return None
    body = wire.decode(path.read_bytes(), "run_checkpoint")
    return body["updates"], sum(c["env_steps"] for c in body["collectors"])


def session_processes(run_dir):
    return session_leftovers(run_dir)


def test_sigint_exits_0_within_10s_with_a_checkpoint_and_no_ray_left(tmp_path):
    proc = start_train(tmp_path, "run.target_return=1e9", "run.max_wall_s=120.0")
    try:
        wait_until(
            lambda: (
                (tmp_path / "ray_session.json").exists()
                and (tmp_path / "metrics.jsonl").exists()
                and (tmp_path / "metrics.jsonl").read_text().count("charts/learner_updates") > 2
            ),
            90,
            "training to start",
        )
        proc.send_signal(signal.SIGINT)
        start = time.time()
        proc.wait(timeout=10)
        assert time.time() - start < 10
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, proc.stdout.read()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["stop_reason"] == "interrupted"
    assert checkpoint_counters(tmp_path)[0] > 0
    # The counters read at the stop reach the summary: it agrees with the final checkpoint.
    assert summary["learner_updates"] == checkpoint_counters(tmp_path)[0]
    wait_until(lambda: not session_processes(tmp_path), 10, "the job's Ray processes to exit")


def test_sigkilled_driver_resumes_counters_and_solves(tmp_path):
    proc = start_train(tmp_path, "run.checkpoint_period_s=1.0", "run.max_wall_s=200.0", "run.seed=2")
    try:
        # Killed at the first checkpoint with some training in it: the job
        # solves after about 1,000-2,000 updates, and must not have ended first.
        updates, steps = wait_until(
            lambda: (c := checkpoint_counters(tmp_path)) and c[0] > 100 and c, 120, "a checkpoint after some training"
        )
        assert proc.poll() is None, "the job ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    # The last checkpoint on disk is what resume continues from.
    updates, steps = checkpoint_counters(tmp_path)
    first_session = (tmp_path / "ray_session.json").read_text()
    resumed = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "resume", str(tmp_path)], capture_output=True, text=True, timeout=300
    )
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["resumed_at"]["updates"] == updates
    assert summary["resumed_at"]["env_steps"] == steps
    assert summary["learner_updates"] > updates and summary["env_steps"] > steps
    assert summary["solved"], summary["best_eval_return"]
    # The first progress line after resuming already counts from the checkpoint.
    first = next(l for l in resumed.stderr.splitlines() if l.startswith("["))
    assert int(first.split("steps")[1].split()[0].replace(",", "")) >= steps
    assert not session_processes(tmp_path)  # nothing left of the resumed run's Ray ...
    (tmp_path / "ray_session.json").write_text(first_session)
    assert not session_processes(tmp_path)  # ... nor of the killed one's (resume reaped it)
