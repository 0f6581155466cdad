"""deploy/job/run.py, the one life of a job, over a Job made here: turns until
a stop condition, the checkpoint written by run.py from what the job saves,
the job's report in summary.json, and a failure recorded as failed."""

import json
import time

import pytest

from common import wire
from common.config import load
from deploy.job import run
from deploy.job.errors import JobError
from deploy.job.monitor import Counters
from deploy.job.process.signals import StopRequest
from deploy.rundir import checkpoint
from deploy.rundir.layout import RunDirError


class CountingJob:
    """100 env steps and 3 updates a turn; what each call was, in order."""

    def __init__(self, fail_on_turn=None, save_error=None, turn_s=0.0):
        self.calls, self.turns = [], 0
        self.fail_on_turn, self.save_error, self.turn_s = fail_on_turn, save_error, turn_s

    def start(self):
        self.calls.append("start")

    def turn(self):
        self.turns += 1
        time.sleep(self.turn_s)
        if self.turns == self.fail_on_turn:
            raise JobError("the collector 0 failed: boom")

    def poll(self):
        return Counters(env_steps=100 * self.turns, updates=3 * self.turns, replay_size=10 * self.turns), []

    def save(self, snapshots):
        self.calls.append(f"save snapshots={snapshots}")
        if self.save_error is not None:
            raise self.save_error
        progress = [{"env_steps": 100 * self.turns, "episodes": self.turns, "rng": ""}]
        return wire.encode(checkpoint.LEARNER_KIND, {"updates": 3 * self.turns}), progress

    def stop(self, hurry):
        self.calls.append(f"stop hurry={hurry}")

    def report(self):
        return {"collectors": [{"index": 0}], "turns": self.turns}

    def kill(self):
        self.calls.append("kill")


def live(tmp_path, job, overrides=()):
    config = load(None, ["actors.num_collectors=1", "run.max_env_steps=500", *overrides])
    session = run.Session.of(config, tmp_path)
    monitor = run.open_monitor(session, time.time())
    return config, run.run(session, monitor, lambda: job, StopRequest())


def test_the_job_turns_to_its_budget_then_stops_and_is_checkpointed_once(tmp_path):
    job = CountingJob()
    config, summary = live(tmp_path, job)
    assert job.turns == 5  # 500 env steps at 100 a turn
    assert job.calls == ["start", "stop hurry=False", "save snapshots=True", "kill"]
    assert summary["stop_reason"] == "max_env_steps" and summary["env_steps"] == 500
    assert summary["learner_updates"] == 15 and summary["turns"] == 5  # the job's report is in the summary
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["collectors"] == [{"index": 0}] and on_disk["status"] == "finished"
    _, state = checkpoint.read(tmp_path, config.actors.num_collectors)
    assert state.updates == 15 and state.collectors == [{"env_steps": 500, "episodes": 5, "rng": ""}]
    assert state.run_id == summary["run_id"]


def test_a_checkpoint_is_written_whenever_one_is_due(tmp_path):
    job = CountingJob(turn_s=0.01)
    live(tmp_path, job, ["run.checkpoint_period_s=0.005"])
    # After every turn (each takes past the period), and the final one after the stop.
    assert job.calls == ["start", *["save snapshots=True"] * 5, "stop hurry=False", "save snapshots=True", "kill"]


def test_a_failed_turn_is_a_failed_run_with_the_jobs_report(tmp_path):
    job = CountingJob(fail_on_turn=2)
    with pytest.raises(JobError, match="boom"):
        live(tmp_path, job)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["status"] == "failed" and on_disk["error"] == "the collector 0 failed: boom"
    assert on_disk["turns"] == 2
    assert "kill" in job.calls and not any(c.startswith("save") for c in job.calls)


def test_a_checkpoint_that_cannot_be_written_names_the_run_directory(tmp_path):
    job = CountingJob(save_error=OSError(28, "No space left on device"))
    with pytest.raises(RunDirError, match="cannot write the checkpoint \\(No space left on device\\); the previous"):
        live(tmp_path, job)
    assert json.loads((tmp_path / "summary.json").read_text())["status"] == "failed"


def test_a_hurried_stop_writes_no_final_checkpoint(tmp_path):
    job = CountingJob()
    stop = StopRequest()
    stop.requested.set()
    stop.hurry.set()
    config = load(None, ["actors.num_collectors=1"])
    session = run.Session.of(config, tmp_path)
    summary = run.run(session, run.open_monitor(session, time.time()), lambda: job, stop)
    assert summary["status"] == "interrupted" and job.turns == 0
    assert job.calls == ["start", "stop hurry=True", "kill"]
