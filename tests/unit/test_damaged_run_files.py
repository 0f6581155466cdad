"""Run files that are damaged (malformed, nested too deeply, not text) are refused in one line or ignored,
never a traceback: ray_session.json for resume and runs, metrics.jsonl for plot."""

import json

import numpy as np
import psutil
import pytest
from test_plot import run_cli as plot_cli

from deploy.cli.main import main as qfleet
from deploy.job import session
from deploy.rundir.layout import CONFIG_FILE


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
