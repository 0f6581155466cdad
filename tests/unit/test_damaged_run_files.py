"""Run files that are damaged (malformed, nested too deeply, not text) are refused in one line or ignored,
never a traceback: ray_session.json for resume and runs, metrics.jsonl for plot. And run and sweep files
that are a FIFO or a link to /dev/zero: never waited on or read forever by runs, plot, tune --resume, eval."""

import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import psutil
import pytest
from test_eval_cli import make_run
from test_plot import run_cli as plot_cli
from test_plot import write_run as write_metrics_run
from test_sweep import started_sweep

from deploy.cli.main import main as qfleet
from deploy.job.process import session
from deploy.rundir.layout import BEST_POLICY_FILE, CONFIG_FILE, METRICS_FILE, SUMMARY_FILE
from deploy.rundir.sweep_dir import STARTED_FILE, SWEEP_FILE, TRIALS_FILE


@pytest.mark.parametrize(
    "body",
    [
        '{"driver_pid": "x", "driver_create_time": [], "processes": [1, {"pid": "2"}, {"pid": 3, "create_time": "z"}]}',
        '{"driver_pid": 1, "driver_create_time": 0, "processes": {"pid": 3}}',
        "[" * 50_000 + "]" * 50_000,
        '"just a string"',
        "\x00\xff garbage",
    ],
)
def test_a_malformed_session_file_names_no_process_and_reaps_nothing(tmp_path, body):
    (tmp_path / session.SESSION_FILE).write_text(body, errors="surrogateescape")
    assert session.driver_alive(tmp_path) is None
    assert session.session_leftovers(tmp_path) == []
    assert session.reap_orphans(tmp_path) == 0


def test_valid_entries_of_a_session_file_are_still_read(tmp_path):
    me = psutil.Process()
    (tmp_path / session.SESSION_FILE).write_text(
        json.dumps(
            {
                "driver_pid": me.pid,
                "driver_create_time": me.create_time(),
                "processes": ["junk", {"pid": me.pid, "create_time": me.create_time()}],
            }
        )
    )
    assert session.driver_alive(tmp_path) == me.pid
    assert [p.pid for p in session.session_leftovers(tmp_path)] == [me.pid]


def test_runs_lists_a_run_whose_session_file_is_malformed(tmp_path, capsys):
    run = tmp_path / "r"
    run.mkdir()
    (run / CONFIG_FILE).write_text("{}")
    (run / session.SESSION_FILE).write_text('{"driver_pid": [], "processes": [{"pid": {}}]}')
    assert qfleet(["runs", str(tmp_path)]) == 0
    assert capsys.readouterr().out.splitlines()[1].startswith("r ")


def test_plot_refuses_random_bytes_and_deep_json_in_one_line(tmp_path, capsys):
    binary = tmp_path / "binary"
    binary.mkdir()
    (binary / "metrics.jsonl").write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    code, _, err = plot_cli(capsys, str(binary), "--out", str(tmp_path / "b.png"))
    assert code == 2 and err.count("\n") == 1 and "not a text file" in err
    deep = tmp_path / "deep"
    deep.mkdir()
    row = json.dumps({"step": 1, "time": 1.0, "charts/eval_return": 2.0})
    (deep / "metrics.jsonl").write_text("[" * 100_000 + "]" * 100_000 + "\n" + row + "\n")
    code, _, err = plot_cli(capsys, str(deep), "--out", str(tmp_path / "d.png"))
    assert code == 2 and err.count("\n") == 1 and "metrics.jsonl:1: not a metrics row (nested too deeply)" in err


# ---------------------------------------------------------------- FIFOs and /dev/zero where a run file should be

ROOT = Path(__file__).resolve().parents[2]
# A command that waits on a FIFO would never end, one that reads /dev/zero never stop:
# each runs in its own process, under a deadline and a memory cap (not the machine's memory).
DEADLINE_S = 60
MEMORY_CAP = 2 << 30


def plant(path: Path, kind: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)
    if kind == "fifo":
        os.mkfifo(path)  # nothing ever writes it: a reader that opens it blocking waits for ever
    else:
        path.symlink_to("/dev/zero")  # endless zeros: a reader without a bound reads until memory runs out


def _capped() -> None:
    resource.setrlimit(resource.RLIMIT_DATA, (MEMORY_CAP, MEMORY_CAP))


def qfleet_each(*commands: list) -> list[subprocess.CompletedProcess]:
    """Each `qfleet ARGV` in its own process, all at once; each must end within the deadline."""
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", *map(str, argv)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=_capped,
        )
        for argv in commands
    ]
    done = []
    try:
        for argv, proc in zip(commands, procs):
            try:
                out, err = proc.communicate(timeout=DEADLINE_S)
            except subprocess.TimeoutExpired:
                pytest.fail(
                    f"qfleet {' '.join(map(str, argv))}: still running after {DEADLINE_S} s (waiting on a FIFO?)"
                )
            done.append(subprocess.CompletedProcess(argv, proc.returncode, out, err))
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    for result in done:
        assert "Traceback" not in result.stderr and "Error:" not in result.stderr, result
    return done


def one_line(result: subprocess.CompletedProcess, *words: str) -> str:
    assert result.returncode == 2 and result.stderr.count("\n") == 1, result
    for word in words:
        assert word in result.stderr, result
    return result.stderr


KINDS = ("fifo", "zero")


def test_runs_lists_every_run_whose_files_are_fifos_or_dev_zero_and_says_which_file(tmp_path):
    for kind in KINDS:
        for name in (SUMMARY_FILE, CONFIG_FILE, session.SESSION_FILE, "checkpoint/run.msgpack"):
            run = tmp_path / f"{kind}-{name.replace('/', '-')}"
            run.mkdir()
            (run / CONFIG_FILE).write_text(json.dumps({"env": {"id": "CartPole-v1"}}))
            plant(run / name, kind)
    (result,) = qfleet_each(["runs", tmp_path])
    assert result.returncode == 0 and result.stderr == "", result
    lines = {line.split()[0]: line for line in result.stdout.splitlines()[1:]}
    assert len(lines) == 8  # none skipped: each has a config.json or a file it names
    for kind in KINDS:
        for name in (SUMMARY_FILE, CONFIG_FILE):
            assert f"unknown: {name}: not a regular file" in lines[f"{kind}-{name}"]  # said, beside its status
        for name in (session.SESSION_FILE, "checkpoint-run.msgpack"):  # not running, not resumable: as if absent
            assert lines[f"{kind}-{name}"].split()[1:] == ["CartPole-v1", "-", "-", "-", "-", "-", "unknown"]


def test_plot_refuses_metrics_that_are_a_fifo_or_dev_zero_and_draws_without_such_a_config_or_trials_table(tmp_path):
    commands, drawn = [], []
    for kind in KINDS:
        write_metrics_run(tmp_path / f"metrics-{kind}", 1.0)
        plant(tmp_path / f"metrics-{kind}" / METRICS_FILE, kind)
        commands.append(["plot", tmp_path / f"metrics-{kind}", "--out", tmp_path / f"m-{kind}.png"])
        write_metrics_run(tmp_path / f"config-{kind}", 1.0)
        plant(tmp_path / f"config-{kind}" / CONFIG_FILE, kind)
        # A sweep whose trials table is a FIFO or /dev/zero: its trials named by their directories.
        sweep = tmp_path / f"sweep-{kind}"
        write_metrics_run(sweep / "trial_ab_00000" / "run", 1.0)
        (sweep / SWEEP_FILE).write_text("{}")
        plant(sweep / TRIALS_FILE, kind)
        drawn += [tmp_path / f"config-{kind}", sweep]
    commands.append(["plot", *drawn, "--out", tmp_path / "drawn.png"])  # one figure: drawing is the slow part
    *refused, result = qfleet_each(*commands)
    for kind, refusal in zip(KINDS, refused):
        one_line(refusal, f"qfleet plot: {tmp_path / f'metrics-{kind}' / METRICS_FILE}: not a regular file")
        assert not (tmp_path / f"m-{kind}.png").exists()
    assert result.returncode == 0 and result.stderr.count("no usable config.json") == 2, result
    assert (tmp_path / "drawn.png").stat().st_size > 10_000


def test_tune_resume_refuses_sweep_files_that_are_a_fifo_or_dev_zero_before_ray_starts(tmp_path):
    commands = []
    for kind in KINDS:
        for name in (SWEEP_FILE, STARTED_FILE, TRIALS_FILE):
            sweep = started_sweep(tmp_path / f"{kind}-{name}")
            plant(sweep / name, kind)
            commands.append(["tune", "--resume", sweep])
    results = qfleet_each(*commands)
    for kind, (spec, started, trials) in zip(KINDS, (results[:3], results[3:])):
        one_line(spec, f"{tmp_path / f'{kind}-{SWEEP_FILE}' / SWEEP_FILE}: not a regular file")
        one_line(started, f"{tmp_path / f'{kind}-{STARTED_FILE}' / STARTED_FILE}: not a regular file")
        trials_file = tmp_path / f"{kind}-{TRIALS_FILE}" / TRIALS_FILE
        one_line(trials, f"{trials_file}: {'not a regular file' if kind == 'fifo' else 'a symbolic link'}")
    assert "starting an embedded Ray" not in "".join(r.stderr for r in results)


def test_eval_refuses_a_config_checkpoint_or_best_policy_that_is_a_fifo_or_dev_zero(tmp_path):
    commands, files = [], []
    for kind in KINDS:
        for name in (CONFIG_FILE, "checkpoint/run.msgpack", BEST_POLICY_FILE):
            run = tmp_path / f"{kind}-{name.replace('/', '-')}"
            make_run(run)
            plant(run / name, kind)
            commands.append(["eval", run, "--episodes", "1"])
            files.append(run / name)
    for result, path in zip(qfleet_each(*commands), files):
        one_line(result, f"qfleet eval: {path}: not a regular file")
