"""On a terminal the live progress line fits its width: read through a pseudo-terminal of 80 columns."""

import json
import os
import pty
import re
import select
import shlex
import signal
import subprocess
import sys
import time

import pytest
import waiting

from deploy.rundir.session import session_leftovers


def test_the_live_line_never_exceeds_80_columns(tmp_path):
    leader, follower = os.openpty()
    env = {**os.environ, "COLUMNS": "80", "LINES": "24"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "train",
            "--local",
            "--out",
            str(tmp_path / "run"),
            "--set",
            "run.max_wall_s=15",
            "--set",
            "run.target_return=1e9",
            "--set",
            "run.progress_period_s=0.2",
        ],
        stdin=subprocess.DEVNULL,
        stdout=follower,
        stderr=follower,
        env=env,
    )
    os.close(follower)
    out = b""
    while True:
        try:
            chunk = os.read(leader, 65536)
        except OSError:  # EIO: the child closed the terminal
            break
        if not chunk:
            break
        out += chunk
    os.close(leader)
    assert proc.wait(timeout=120) == 0
    text = re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", out.decode(errors="replace"))
    shown = [piece for line in text.split("\n") for piece in line.split("\r") if piece.strip()]
    progress = [p for p in shown if p.startswith("[")]
    assert len(progress) >= 2, text[-2000:]  # the line was redrawn
    assert max(map(len, progress)) <= 80, max(progress, key=len)
    assert any("steps" in p and "eval" in p for p in progress)


def small_run_args(run, wall_s):
    return [
        "train",
        "--out",
        str(run),
        "--set",
        f"run.max_wall_s={wall_s}",
        "--set",
        "run.target_return=1e9",
        "--set",
        "run.checkpoint_period_s=2",
    ]


def assert_resumable_checkpoint(run):
    from common.config import load
    from common.specs import env_info, net_spec
    from deploy.rundir import checkpoint

    config = checkpoint.read_config(run)
    learner_state, state = checkpoint.read(run, config.actors.num_collectors)
    checkpoint.check_learner_state(run, learner_state, config.learner, net_spec(config, env_info(config)))
    assert state.updates > 0 and load(None).env.id == config.env.id


@pytest.mark.parametrize("pipe", ["stdout", "stdout and stderr"])
def test_a_reader_that_goes_away_does_not_end_the_run(tmp_path, pipe):
    """`qfleet train | head -3` and `qfleet train 2>&1 | head -3`: once head has
    its lines, writes fail (EPIPE); the run goes on to its budget and ends with
    its summary and a checkpoint."""
    run = tmp_path / "run"
    command = " ".join(shlex.quote(a) for a in [sys.executable, "-m", "deploy.cli", *small_run_args(run, 10)])
    redirect = "2>&1" if pipe == "stdout and stderr" else ""
    status = tmp_path / "status"
    script = f"{command} {redirect} | head -3; echo ${{PIPESTATUS[0]}} > {shlex.quote(str(status))}"
    done = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=180)
    assert status.read_text().strip() == "0", done.stderr[-2000:]
    if redirect:
        assert len(done.stdout.splitlines()) == 3
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["stop_reason"] == "max_wall_s"
    assert_resumable_checkpoint(run)


def close_the_terminal_of(shell_command: str, started) -> None:
    """Runs shell_command in the foreground of a shell in a new terminal, as
    an ssh session's, and closes the terminal once started(output so far)
    holds: the kernel hangs up the shell and its foreground job."""
    pid, leader = pty.fork()
    if pid == 0:  # the child: a shell in the terminal, running the command in its foreground
        # As sshd starts a login shell: SIGHUP at its default, not blocked. pytest's process may hold it
        # otherwise after earlier tests; a shell that starts with SIGHUP ignored keeps it ignored, does not
        # exit on the hang-up, and so the kernel never hangs up its foreground job.
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGHUP})
        signal.signal(signal.SIGHUP, signal.SIG_DFL)
        os.execv("/bin/bash", ["bash", "-c", f"{shell_command}; echo after"])
    seen = b""
    deadline = time.monotonic() + 120
    while not started(seen):
        assert time.monotonic() < deadline, seen[-2000:]
        readable, _, _ = select.select([leader], [], [], 0.5)
        if readable:
            try:
                seen += os.read(leader, 65536)
            except OSError:
                break
    time.sleep(3)  # replay filled, a checkpoint or two
    os.close(leader)  # the terminal goes away
    os.waitpid(pid, 0)


def replay_filled(output: bytes) -> bool:
    """A progress line after the first one that shows transitions in replay."""
    return b"replay" in output.rpartition(b"steps/s")[2] and b"replay        0" not in output[-200:]


def test_a_terminal_that_closes_stops_the_run_cleanly_and_it_resumes(tmp_path):
    """The ssh session drops: the shell in the terminal is hung up and the
    kernel hangs up its foreground job, qfleet and every process it started.
    Ray's processes start with SIGHUP blocked, so only the driver takes it:
    a clean stop (summary, checkpoint, snapshots), and a resume goes on."""
    run = tmp_path / "run"
    command = " ".join(shlex.quote(a) for a in [sys.executable, "-m", "deploy.cli", *small_run_args(run, 60)])
    close_the_terminal_of(command, replay_filled)
    waiting.wait_until(lambda: (run / "summary.json").exists(), 60, "the summary of the hung-up run")
    waiting.wait_until(lambda: not session_leftovers(run), 30, "Ray's processes gone")
    summary = json.loads((run / "summary.json").read_text())
    # How this process holds SIGHUP, should the hang-up miss the run again.
    held = signal.getsignal(signal.SIGHUP), signal.SIGHUP in signal.pthread_sigmask(signal.SIG_BLOCK, [])
    assert summary["status"] == "interrupted", (summary.get("error"), f"pytest's SIGHUP handler, blocked: {held}")
    assert_resumable_checkpoint(run)

    config = json.loads((run / "config.json").read_text())
    config["run"]["max_wall_s"] = summary["total_wall_s"] + 6  # a short second session
    (run / "config.json").write_text(json.dumps(config))
    resumed = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "resume", str(run)], capture_output=True, text=True, timeout=180
    )
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    after = json.loads((run / "summary.json").read_text())
    assert after["resumed_at"]["updates"] > 0 and sum(s["restored_items"] for s in after["shards"]) > 0


def test_under_nohup_a_closed_terminal_does_not_stop_the_run(tmp_path):
    """`nohup qfleet train ... > log` asks the run to outlive its terminal:
    the hang-up is ignored, and the run goes on to its budget."""
    run, log = tmp_path / "run", tmp_path / "train.log"
    command = " ".join(shlex.quote(a) for a in ["nohup", sys.executable, "-m", "deploy.cli", *small_run_args(run, 14)])
    close_the_terminal_of(
        f"{command} > {shlex.quote(str(log))} 2>&1", lambda _: log.exists() and replay_filled(log.read_bytes())
    )
    lines_at_hang_up = log.read_text().count("steps/s")
    waiting.wait_until(lambda: (run / "summary.json").exists(), 90, "the summary of the nohup'd run")
    waiting.wait_until(lambda: not session_leftovers(run), 30, "Ray's processes gone")
    summary = json.loads((run / "summary.json").read_text())
    assert (summary["status"], summary["stop_reason"]) == ("finished", "max_wall_s"), log.read_text()[-2000:]
    assert log.read_text().count("steps/s") > lines_at_hang_up + 1  # it went on after the hang-up, reporting
