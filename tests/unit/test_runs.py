"""`qfleet runs`: each run's status and numbers are read from the files a run leaves behind.

The fixture writes those files as the job does: summary.json and config.json
as JSON, the checkpoint with deploy.rundir.checkpoint.write, ray_session.json with a
driver pid and start time (this test's own process for a live driver).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import psutil
import pytest
from cli_runner import run_command

from deploy.cli.runs import add_runs_parser
from deploy.rundir import checkpoint
from deploy.rundir.layout import CONFIG_FILE, SESSION_FILE
from deploy.tools import runs
from deploy.tools.runs import read_run, read_runs, sort_runs


def write_json(path: Path, value) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value))


def summary(**fields) -> dict:
    base = {
        "env_id": "CartPole-v1",
        "solved": False,
        "time_to_solve_s": None,
        "final_eval_return": 100.0,
        "env_steps": 10_000,
        "learner_updates": 500,
        "wall_s": 30.0,
        "stop_reason": "max_wall_s",
        "best_eval_return": 120.0,
    }
    return {**base, **fields}


def config(env_id: str = "CartPole-v1") -> dict:
    return {"env": {"id": env_id, "kwargs": {}}, "run": {"seed": 0}}


def session(path: Path, pid: int, create_time: float) -> None:
    write_json(path / SESSION_FILE, {"driver_pid": pid, "driver_create_time": create_time, "processes": []})


def write_run(path: Path, env_id: str = "CartPole-v1", **summary_fields) -> Path:
    """A run folder with config.json for `env_id` and summary.json with `summary_fields`."""
    write_json(path / CONFIG_FILE, config(env_id))
    write_json(path / "summary.json", summary(env_id=env_id, **summary_fields))
    return path


def dead_pid() -> tuple[int, float]:
    """The pid and start time of a process that has exited."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    create_time = psutil.Process(proc.pid).create_time()
    proc.wait()
    return proc.pid, create_time


def write_checkpoint(path: Path, steps: list[int], elapsed: float, best: float | None) -> None:
    collectors = [{"env_steps": n, "episodes": n // 100, "rng": ""} for n in steps]
    checkpoint.write(path, b"learner state", checkpoint.RunState(len(steps) * 10, collectors, elapsed, best))


def _ended_runs(tmp_path: Path) -> None:
    """Runs whose summary says how they ended: finished, interrupted, failed (no driver alive)."""
    pid, created = dead_pid()
    finished = write_run(
        tmp_path / "finished",
        status="finished",
        solved=True,
        time_to_solve_s=8.9,
        env_steps=34_088,
        wall_s=21.4,
        best_eval_return=500.0,
        stop_reason="solved",
    )
    session(finished, pid, created)  # its driver has exited
    write_checkpoint(finished, [99], 1.0, 1.0)  # a checkpoint beside a summary does not make it resumable

    write_run(
        tmp_path / "interrupted",
        status="interrupted",
        stop_reason="interrupted",
        env_steps=5_000,
        wall_s=30.0,
        total_wall_s=45.0,
    )  # resumed once: total_wall_s counts both attempts

    write_run(
        tmp_path / "failed",
        "qfleet/GridWorld-v0",
        status="failed",
        error="collector 0 died: out of memory\nTraceback ...",
        stop_reason=None,
        best_eval_return=None,
    )


def _live_or_resumable_runs(tmp_path: Path) -> None:
    """Runs a checkpoint and a session say more of: resumable, running, resumed (its new driver alive)."""
    me = psutil.Process()
    resumable = tmp_path / "resumable"
    write_json(resumable / CONFIG_FILE, config("Acrobot-v1"))
    write_checkpoint(resumable, [1_000, 500], 12.5, -250.0)
    # A session whose pid is ours but whose start time is not: the pid was reused, the driver is gone.
    session(resumable, me.pid, me.create_time() - 1000.0)

    running = tmp_path / "running"
    write_json(running / CONFIG_FILE, config())
    write_checkpoint(running, [2_000], 40.0, 80.0)
    session(running, me.pid, me.create_time())

    # A resumed run: its earlier attempt's summary says interrupted, its new driver is alive.
    resumed = write_run(tmp_path / "resumed", status="interrupted", stop_reason="interrupted")
    session(resumed, me.pid, me.create_time())


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    _ended_runs(tmp_path)
    _live_or_resumable_runs(tmp_path)

    # Written before summary.json had "status".
    write_json(tmp_path / "old-interrupted" / "summary.json", summary(stop_reason="interrupted"))
    write_json(tmp_path / "old-finished" / "summary.json", summary(stop_reason="max_env_steps", wall_s=99.0))

    write_json(tmp_path / "only-config" / CONFIG_FILE, config("MountainCar-v0"))
    (tmp_path / "empty").mkdir()
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("not a run")
    (tmp_path / "stray.json").write_text("{}")
    return tmp_path


def test_each_status_comes_from_the_run_files(folder):
    rows = {r.name: r for r in read_runs(folder)}
    assert {name: r.status for name, r in rows.items()} == {
        "failed": "failed",
        "finished": "finished",
        "interrupted": "interrupted",
        "old-finished": "finished",
        "old-interrupted": "interrupted",
        "only-config": "unknown",
        "resumable": "resumable",
        "resumed": "running",
        "running": "running",
    }  # empty/ and notes/ hold no run; stray.json is not a directory
    assert rows["failed"].error == "collector 0 died: out of memory"
    assert rows["finished"].error is None and rows["interrupted"].error is None


def test_numbers_come_from_the_summary_or_the_checkpoint(folder):
    rows = {r.name: r for r in read_runs(folder)}
    f = rows["finished"]
    assert (f.env, f.solved, f.time_to_solve_s, f.best_eval_return, f.env_steps, f.wall_s) == (
        "CartPole-v1",
        True,
        8.9,
        500.0,
        34_088,
        21.4,
    )
    assert rows["failed"].env == "qfleet/GridWorld-v0" and rows["failed"].best_eval_return is None
    r = rows["resumable"]  # no summary: the checkpoint's collectors, time spent and best eval
    assert (r.env, r.solved, r.env_steps, r.wall_s, r.best_eval_return) == ("Acrobot-v1", None, 1_500, 12.5, -250.0)
    assert rows["running"].env_steps == 2_000 and rows["running"].wall_s == 40.0
    assert rows["only-config"].env == "MountainCar-v0" and rows["only-config"].env_steps is None
    assert rows["interrupted"].wall_s == 45.0 and rows["old-finished"].wall_s == 99.0


def test_a_corrupt_checkpoint_still_lists_the_run(folder):
    (folder / "resumable" / "checkpoint" / "run.msgpack").write_bytes(b"\x80\x04 not msgpack")
    row = read_run(folder / "resumable")
    assert row.status == "resumable" and row.env_steps is None and row.wall_s is None


def test_sort_by_any_column_with_missing_values_last(folder):
    rows = read_runs(folder)
    # Ties keep the name order; a running run's numbers come from its checkpoint (resumed/ has none).
    assert [r.name for r in sort_runs(rows, "best-eval", reverse=True)] == [
        "finished",
        "interrupted",
        "old-finished",
        "old-interrupted",
        "running",
        "resumable",
        "failed",
        "only-config",
        "resumed",
    ]
    assert [r.name for r in sort_runs(rows, "best-eval")][:2] == ["resumable", "running"]
    steps = [r.env_steps for r in sort_runs(rows, "env-steps") if r.env_steps is not None]
    assert steps == sorted(steps)
    for key in runs.SORT_KEYS:
        assert len(sort_runs(rows, key)) == len(rows)


def run_cli(capsys, *argv):
    return run_command(capsys, add_runs_parser, "runs", *argv)


def test_table_has_one_line_per_run(folder, capsys):
    code, out, err = run_cli(capsys, str(folder), "--sort", "wall")
    assert code == 0 and err == ""
    lines = out.splitlines()
    assert lines[0].split() == [
        "name",
        "env",
        "solved",
        "time",
        "to",
        "solve",
        "best",
        "eval",
        "env",
        "steps",
        "wall",
        "status",
    ]
    assert len(lines) == 1 + 9
    finished = next(l for l in lines if l.startswith("finished "))
    assert finished.split() == ["finished", "CartPole-v1", "yes", "8.9s", "500.0", "34,088", "21.4s", "finished"]
    failed = next(l for l in lines if l.startswith("failed "))
    assert failed.endswith("failed: collector 0 died: out of memory")
    assert [l.split()[0] for l in lines[1:]] == [  # by wall time, ties by name, none last
        "resumable",
        "finished",
        "failed",
        "old-interrupted",
        "running",
        "interrupted",
        "old-finished",
        "only-config",
        "resumed",
    ]


def test_json_is_one_list(folder, capsys):
    code, out, _ = run_cli(capsys, str(folder), "--json", "--sort", "status")
    rows = json.loads(out)
    assert code == 0 and isinstance(rows, list) and len(rows) == 9
    assert [r["status"] for r in rows] == sorted(r["status"] for r in rows)
    resumable = next(r for r in rows if r["name"] == "resumable")
    assert resumable == {
        "name": "resumable",
        "path": str(folder / "resumable"),
        "env": "Acrobot-v1",
        "solved": None,
        "time_to_solve_s": None,
        "best_eval_return": -250.0,
        "env_steps": 1500,
        "wall_s": 12.5,
        "status": "resumable",
        "error": None,
        "q_error": None,
        "eval_epsilon": None,  # its config.json does not say (a run's always does)
    }


def test_a_q_error_column_appears_for_runs_with_an_exact_model(tmp_path, capsys):
    for name, extra in (("grid", {"q_error": 0.0123, "env_id": "qfleet/GridWorld-v0"}), ("pole", {})):
        d = tmp_path / name
        d.mkdir()
        (d / CONFIG_FILE).write_text("{}")
        (d / "summary.json").write_text(
            json.dumps(
                {
                    "env_id": "CartPole-v1",
                    "status": "finished",
                    "solved": True,
                    "stop_reason": "solved",
                    "best_eval_return": 1.0,
                    **extra,
                }
            )
        )
    code, out, _ = run_cli(capsys, str(tmp_path))
    header, grid, pole = out.splitlines()
    assert code == 0 and "q error" in header and "0.012" in grid and pole.split()[5] == "-"
    (tmp_path / "grid" / "summary.json").unlink()
    (tmp_path / "grid" / CONFIG_FILE).unlink()
    code, out, _ = run_cli(capsys, str(tmp_path))
    assert "q error" not in out.splitlines()[0]  # no run with an exact model: no column


def test_best_eval_carries_the_epsilon_it_was_measured_at(tmp_path, capsys):
    """summary.json's eval_epsilon, else (a summary written before it said so, or a run still going) config.json's."""
    write_run(tmp_path / "breakout", "MinAtar/Breakout-v1", best_eval_return=27.4, eval_epsilon=0.1)
    old = write_run(tmp_path / "old", best_eval_return=500.0)
    write_json(old / CONFIG_FILE, {**config(), "run": {"seed": 0, "eval_epsilon": 0.0}})
    live = tmp_path / "live"
    write_json(live / CONFIG_FILE, {**config(), "run": {"seed": 0, "eval_epsilon": 0.05}})
    write_checkpoint(live, [2_000], 40.0, 80.0)
    me = psutil.Process()
    session(live, me.pid, me.create_time())
    rows = {r.name: r for r in read_runs(tmp_path)}
    assert {name: r.eval_epsilon for name, r in rows.items()} == {"breakout": 0.1, "old": 0.0, "live": 0.05}
    code, out, _ = run_cli(capsys, str(tmp_path))
    header, breakout, live_line, old_line = out.splitlines()
    assert code == 0 and "eval ε" in header
    assert breakout.split()[4:6] == ["27.4", "0.1"] and old_line.split()[4:6] == ["500.0", "0"]
    (tmp_path / "breakout" / "summary.json").unlink()
    (tmp_path / "breakout" / CONFIG_FILE).unlink()
    shutil.rmtree(live)
    code, out, _ = run_cli(capsys, str(tmp_path))
    assert "eval ε" not in out.splitlines()[0]  # every run greedy: best eval says it all


def test_missing_folder_exits_2_and_empty_folder_lists_nothing(tmp_path, capsys):
    code, out, err = run_cli(capsys, str(tmp_path / "nope"))
    assert code == 2 and out == "" and err == f"qfleet runs: {tmp_path / 'nope'}: no such directory\n"
    code, out, err = run_cli(capsys, str(tmp_path), "--json")
    assert code == 0 and json.loads(out) == []


def test_the_digest_is_one_paragraph_of_a_summary():
    from deploy.tools.runs import digest

    summary = {
        "env_id": "CartPole-v1",
        "status": "finished",
        "solved": True,
        "time_to_solve_s": 9.93,
        "final_eval_return": 483.151,
        "env_steps": 169_494,
        "learner_updates": 1_341,
        "wall_s": 39.2,
        "peak_rss_mb": 777.4,
        "placement": {"nodes": [{"node_ip": "127.0.0.2"}, {"node_ip": "127.0.0.3"}, {"node_ip": "127.0.0.4"}]},
        "collectors": [{"node_ip": "127.0.0.3"}, {"node_ip": "127.0.0.4"}],
        "learner": {"host": "actor", "node_ip": "127.0.0.2"},
    }
    text = digest(summary)
    assert "\n" not in text
    assert text == (
        "CartPole-v1: finished, solved in 9.9 s; eval 483.15; 169,494 env steps and 1,341 updates in 39.2 s; "
        "3 nodes (127.0.0.2, 127.0.0.3, 127.0.0.4), collectors on 127.0.0.3, 127.0.0.4, the learner in the actor "
        "on 127.0.0.2; peak 777 MB of summed RSS."
    )
    assert digest({"status": "failed"}).startswith("?: failed, not solved")  # a partial summary still gives a line
    at = digest({**summary, "eval_epsilon": 0.1, "final_eval_return": 10.2, "final_greedy_return": 23.0})
    assert "; eval 10.20 at epsilon 0.1 (greedy 23.00); " in at


def test_a_file_or_a_run_given_for_the_folder_says_so(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("hello")
    code, out, err = run_cli(capsys, str(tmp_path / "notes.txt"))
    assert code == 2 and out == "" and err.count("\n") == 1 and f"{tmp_path / 'notes.txt'}: not a directory" in err
    run = write_run(tmp_path / "one")
    code, out, err = run_cli(capsys, str(run))
    assert code == 0 and err == f"no runs in {run}: it is a run directory itself (qfleet runs {tmp_path})\n"
