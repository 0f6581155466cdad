"""Joining a cluster under one deadline (--connect-timeout): an address that is
not Ray, or a Ray that cannot be joined, refused in one line within it, before
the run directory is made; --local with an address refused."""

from __future__ import annotations

import re
import socket
import subprocess
import sys
import threading
import time

import pytest

from deploy.cli import main as cli
from deploy.job.ray.ray_session import CONNECT_TIMEOUT_S

QFLEET = [sys.executable, "-m", "deploy.cli"]
# How Ray's C++ code starts a log line: [2026-12-24 11:43:21,816 W 8991 8991] rpc_client.h:153: ...
RAY_CPP_LINE = re.compile(r"^\[\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d+ [DIWEF] \d+ \d+\]", re.MULTILINE)
SETTINGS = b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"  # an empty HTTP/2 SETTINGS frame, as a gRPC server's first


@pytest.fixture(params=["silent", "garbage"])
def http2_listener(request):
    """A 127.0.0.1 port that answers an HTTP/2 client preface with SETTINGS,
    as gRPC does (so qfleet's first probe passes), then either says nothing
    or answers garbage: not Ray. Yields its port."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    conns: list[socket.socket] = []

    def serve(conn: socket.socket) -> None:
        try:
            if conn.recv(65536):
                conn.sendall(SETTINGS)
            while conn.recv(65536):
                if request.param == "garbage":
                    conn.sendall(b"\xff" * 64)
        except OSError:
            pass

    def accept() -> None:
        while True:
            try:
                conn, _ = server.accept()
            except OSError:  # closed: the test is over
                return
            conns.append(conn)
            threading.Thread(target=serve, args=(conn,), daemon=True).start()

    threading.Thread(target=accept, daemon=True).start()
    try:
        yield server.getsockname()[1]
    finally:
        server.close()
        for conn in conns:
            conn.close()


def refusal(argv: list[str], timeout_s: float = 60) -> tuple[subprocess.CompletedProcess, float]:
    began = time.monotonic()
    proc = subprocess.run([*QFLEET, *argv], capture_output=True, text=True, timeout=timeout_s)
    return proc, time.monotonic() - began


def only_line(proc: subprocess.CompletedProcess) -> str:
    """The command's whole output: one `qfleet:` line on stderr, nothing else (no Ray lines, no traceback)."""
    assert RAY_CPP_LINE.search(proc.stderr) is None, proc.stderr[-3000:]
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("qfleet: "), proc.stderr[-3000:]
    assert proc.stdout == ""
    return lines[0]


@pytest.mark.parametrize("scheme", ["", "ray://"])
def test_an_http2_listener_that_is_not_ray_is_refused_within_the_connect_timeout(tmp_path, http2_listener, scheme):
    address = f"{scheme}127.0.0.1:{http2_listener}"
    out = tmp_path / "run"
    proc, elapsed = refusal(["train", "--out", str(out), "--address", address, "--connect-timeout", "5"])
    assert proc.returncode == 2
    line = only_line(proc)
    assert address in line and "is not a Ray cluster" in line
    assert elapsed < 5 + 5, f"{elapsed:.1f}s"
    assert not out.exists()  # refused before the run directory was claimed


def test_a_ray_that_answers_but_cannot_be_joined_is_given_up_at_the_deadline(ray_local, tmp_path):
    """The backstop: the address passes every check (it is Ray's GCS), then
    ray.init cannot connect and would retry for minutes. This session's own
    embedded Ray is such a one: it listens on 127.0.0.1 only, and ray.init
    joins a loopback address at this machine's own address instead."""
    import ray
    from ray._private.services import node_ip_address_from_perspective

    if node_ip_address_from_perspective() in ("127.0.0.1", "::1"):  # what ray.init joins in 127.0.0.1's place
        pytest.skip("a machine whose only address is loopback: ray.init would join")
    address = ray.get_runtime_context().gcs_address
    assert address.startswith("127.0.0.1:")
    proc, elapsed = refusal(["train", "--out", str(tmp_path / "run"), "--address", address, "--connect-timeout", "5"])
    assert proc.returncode == 2
    assert RAY_CPP_LINE.search(proc.stderr) is None, proc.stderr[-3000:]
    failures = [line for line in proc.stderr.splitlines() if line.startswith("qfleet:")]
    assert len(failures) == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert address in failures[0] and "had not connected within 5s" in failures[0]
    # The check passed, so the run directory was claimed and Ray's start-up said; nothing else was printed.
    assert len(proc.stderr.splitlines()) == 2, proc.stderr[-3000:]
    assert elapsed < 5 + 5, f"{elapsed:.1f}s"


@pytest.mark.parametrize("given", ["flag", "RAY_ADDRESS"])
def test_a_refused_address_leaves_no_run_directory(tmp_path, capsys, monkeypatch, given):
    out = tmp_path / "run"
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    argv = ["train", "--out", str(out)]
    if given == "flag":
        argv += ["--address", "127.0.0.1:1"]
    else:
        monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:1")
    assert cli.main(argv) == 2
    assert capsys.readouterr().err.splitlines() == [
        "qfleet: no Ray cluster answers at 127.0.0.1:1 (Connection refused within 5s)"
    ]
    assert not out.exists()


@pytest.mark.parametrize("command", ["train", "resume"])
def test_local_with_an_address_is_refused_in_one_line(tmp_path, capsys, command):
    out = tmp_path / "run"
    where = ["--out", str(out)] if command == "train" else [str(out)]
    assert cli.main([command, *where, "--local", "--address", "127.0.0.1:1"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        "qfleet: --local runs every component in this process, without Ray: it takes no --address"
    ]
    assert not out.exists()


@pytest.mark.parametrize("value", ["0", "-3", "nan", "inf"])
def test_a_connect_timeout_that_is_no_duration_is_refused(tmp_path, capsys, value):
    assert (
        cli.main(["train", "--out", str(tmp_path / "run"), "--address", "127.0.0.1:1", "--connect-timeout", value]) == 2
    )
    assert capsys.readouterr().err.splitlines() == [
        f"qfleet: --connect-timeout {float(value):g}: expected a number of seconds more than 0"
    ]


@pytest.mark.parametrize("command", [["train"], ["resume", "RUN"]])
def test_the_connect_timeout_defaults_to_ray_sessions(command):
    """The CLI's default is written out there (importing ray_session, which imports ray, would slow every command)."""
    assert cli.build_parser().parse_args(command).connect_timeout == CONNECT_TIMEOUT_S


@pytest.mark.parametrize("http2_listener", ["silent"], indirect=True)  # garbage is refused before the signal
def test_sigterm_ends_a_command_waiting_on_an_address_within_seconds(tmp_path, http2_listener):
    """A silent listener holds the Ray call for the whole --connect-timeout; a
    signal meanwhile ends the wait at once, in one line, with nothing made."""
    import signal

    out = tmp_path / "run"
    address = f"127.0.0.1:{http2_listener}"
    proc = subprocess.Popen(
        [*QFLEET, "train", "--out", str(out), "--address", address, "--connect-timeout", "60"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(2)
    proc.send_signal(signal.SIGTERM)
    signalled = time.monotonic()
    try:
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert time.monotonic() - signalled < 10
    assert proc.returncode == 130, err
    lines = err.splitlines()
    assert lines == ["qfleet: stopped by SIGTERM while checking --address"], err
    assert not out.exists()
