"""`qfleet tune` end to end on CartPole: trials as whole jobs, the trials table, best.toml, a killed driver resumed."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import waiting
from tracking_servers import MlflowServer

from common.config import load
from deploy.rundir.layout import CONFIG_FILE
from deploy.rundir.session import session_leftovers

QFLEET = [sys.executable, "-m", "deploy.cli"]
CONFIG = "deploy/configs/cartpole.toml"
SPACE = "[learner.lr]\nloguniform = [1e-3, 5e-3]\n[replay.samples_per_insert]\nchoice = [1, 2]\n"


def tune(*args, **kw) -> subprocess.Popen:
    return subprocess.Popen([*QFLEET, "tune", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def rows_of(out: Path) -> list[dict]:
    with open(out / "trials.csv") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize(
    "text, words",
    [
        ("[learner.lr]\nloguniform = [1e-2, 1e-4]\n", ["learner.lr", "low < high"]),  # an inverted range
        ("[learner.learning_rate]\nuniform = [1e-4, 1e-2]\n", ["learner.learning_rate", "unknown key"]),
        ("[learner.lr]\ngaussian = [1e-3, 1e-4]\n", ["learner.lr.gaussian", "unknown distribution"]),
    ],
)
def test_a_bad_space_is_refused_in_one_line_before_ray_starts(tmp_path, text, words):
    space = tmp_path / "space.toml"
    space.write_text(text)
    proc = tune(CONFIG, "--space", str(space), "--out", str(tmp_path / "sweep"))
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert stderr.strip().count("\n") == 0 and stderr.startswith("qfleet: "), stderr
    for word in words:
        assert word in stderr
    assert not (tmp_path / "sweep").exists()  # nothing started


def test_a_two_trial_sweep_killed_after_its_first_trial_resumes_once_and_writes_its_table_and_best_config(
    tmp_path, mlflow_server, monkeypatch
):
    """One CI sweep for all of it: two trials one at a time, the driver
    SIGKILLed once the first has finished, then two `--resume` at once: one
    is refused (the sweep directory's lock), the other goes on; the finished
    trial is not run again, the other runs once, and the sweep ends with its
    table, best.toml and each trial's run directory."""
    space = tmp_path / "space.toml"
    space.write_text(SPACE)
    out = tmp_path / "sweep"
    # Tracked in a real MLflow server (run.tracking): every trial a child run of the sweep's.
    monkeypatch.setenv("MLFLOW_TRACKING_URI", mlflow_server.uri)  # the tune processes'
    _sweep_killed_and_resumed(tmp_path, space, out)
    _every_trial_in_mlflow(mlflow_server, out)


def _every_trial_in_mlflow(server: MlflowServer, out: Path) -> None:
    """The sweep is one parent run (the same after the resume); each trial that finished is one
    FINISHED child run named by its trial, with its metrics (a trial killed with its driver may leave a
    second, unfinished one)."""
    client = server.client()
    experiment = client.get_experiment_by_name("qfleet")
    runs = client.search_runs([experiment.experiment_id])  # the session's server: other tests' runs too
    (parent,) = [r for r in runs if r.data.tags.get("qfleet.sweep_dir") == str(out.resolve())]
    assert parent.info.run_name == out.name and parent.info.status == "FINISHED"
    assert parent.data.params["sweep.trials"] == "2"
    assert {a.path for a in client.list_artifacts(parent.info.run_id)} >= {"trials.csv", "best.toml"}
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    finished = {r.info.run_name: r for r in children if r.info.status == "FINISHED"}
    assert set(finished) == {p.parent.name for p in out.glob("trial_*/run")}
    for name, run in finished.items():
        config = json.loads((out / name / "run" / CONFIG_FILE).read_text())
        assert run.data.params["learner.lr"] == str(config["learner"]["lr"])  # the trial's own value
        assert "charts/eval_return" in run.data.metrics and "best-policy.msgpack" in {
            a.path for a in client.list_artifacts(run.info.run_id)
        }


def _start_and_kill_after_a_trial(space: Path, out: Path) -> dict[Path, bytes]:
    """A two-trial sweep, SIGKILLed once its first trial finished and is on record: that trial's summary.json."""
    proc = tune(
        CONFIG,
        "--set",
        "run.tracking=mlflow",
        "--space",
        str(space),
        "--trials",
        "2",
        "--budget-s",
        "30",
        "--scheduler",
        "none",
        "--concurrent",
        "1",
        "--out",
        str(out),
    )
    try:

        def finished_runs():
            return list(out.glob("trial_*/run/summary.json"))

        waiting.wait_until(finished_runs, 300, "a first trial to finish")
        # Tune writes its experiment state every 2 s (deploy/job/sweep/sweep.py): past that, the finished trial is on record.
        time.sleep(4)
        finished_before = {p.parent: p.read_bytes() for p in finished_runs()}
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    return finished_before


def _resume_twice_at_once(out: Path) -> tuple[subprocess.Popen, str, str]:
    """Two `qfleet tune --resume` together: one is refused in one line naming the other, which runs to the
    end: (the one that ran, its stdout, its stderr)."""
    both = [tune("--resume", str(out)), tune("--resume", str(out))]
    try:
        waiting.wait_until(lambda: any(p.poll() is not None for p in both), 60, "one of two resumes to be refused")
        loser = next(p for p in both if p.poll() is not None)
        resumed = next(p for p in both if p is not loser)
        _, refusal = loser.communicate(timeout=10)
        assert loser.returncode == 2 and refusal.count("\n") == 1, refusal
        assert refusal.startswith(f"qfleet: {out}: in use") and str(resumed.pid) in refusal, refusal
        stdout, stderr = resumed.communicate(timeout=400)
    finally:
        for p in both:
            if p.poll() is None:
                p.kill()
    return resumed, stdout, stderr


def _sweep_killed_and_resumed(tmp_path: Path, space: Path, out: Path) -> None:
    finished_before = _start_and_kill_after_a_trial(space, out)
    waiting.wait_until(lambda: not session_leftovers(out), 60, "the killed driver's Ray to be reaped")
    resumed, stdout, stderr = _resume_twice_at_once(out)
    assert resumed.returncode == 0, stderr[-2000:]
    for run, summary in finished_before.items():
        assert (run / "summary.json").read_bytes() == summary  # not run again
        assert not list(run.parent.glob("run.old-*"))  # nor moved aside by a second driver
    assert stderr.count(" started: ") == 2 - len(finished_before)  # each unfinished trial once
    rows = rows_of(out)
    assert len(rows) == 2 and len({r["trial"] for r in rows}) == 2
    for row in rows:
        assert row["status"] in ("solved", "max_wall_s"), row
        assert 1e-3 <= float(row["learner.lr"]) <= 5e-3 and row["replay.samples_per_insert"] in ("1", "2")
        run = Path(row["run_dir"])
        assert (run / "summary.json").exists() and (run / CONFIG_FILE).exists()
        assert row["trial"] in stdout  # the table on the terminal
    best = load(out / "best.toml")
    chosen = [r for r in rows if float(r["learner.lr"]) == best.learner.lr]
    assert len(chosen) == 1 and float(chosen[0]["replay.samples_per_insert"]) == best.replay.samples_per_insert
    assert best.env.id == "CartPole-v1" and best.run.max_wall_s == load(CONFIG).run.max_wall_s  # the base's own budget
    assert not session_leftovers(out)
