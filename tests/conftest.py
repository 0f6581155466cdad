"""Fixtures every test directory shares: an S3-compatible server on 127.0.0.1 (moto's server mode), and one of a test's own."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

# Helper modules whose asserts check for the tests: pytest explains their failures as it does a test's.
pytest.register_assert_rewrite("cli_runner", "cli_examples")

S3_ENV = {"AWS_ACCESS_KEY_ID": "qfleet-test", "AWS_SECRET_ACCESS_KEY": "qfleet-test", "AWS_DEFAULT_REGION": "us-east-1"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def s3_server():
    """(endpoint URL, the environment a client needs): moto's S3 on a free
    port, set in this process's environment for the session (subprocesses
    and Ray clusters started from it inherit it), stopped at the end."""
    port = _free_port()
    server = Path(sys.executable).with_name("moto_server")
    proc = subprocess.Popen(
        [str(server), "-H", "127.0.0.1", "-p", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    endpoint = f"http://127.0.0.1:{port}"
    env = {**S3_ENV, "AWS_ENDPOINT_URL": endpoint}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"moto_server did not start on port {port}") from None
                time.sleep(0.1)
        yield endpoint, env
    finally:
        proc.terminate()
        proc.wait(10)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture
def bucket(s3_server, request):
    """A new, empty bucket's URI (s3://NAME) on the test server."""
    import fsspec

    name = (
        "qfleet-"
        + "".join(c if c.isalnum() else "-" for c in request.node.name.lower())[:40].strip("-")
        + f"-{os.getpid() % 1000}"
    )
    fs = fsspec.filesystem("s3", skip_instance_cache=True)
    fs.mkdir(name)
    return f"s3://{name}"


class OwnS3Server:
    """A moto S3 server of one test's own, to stop (SIGSTOP: the endpoint hangs) and go on (SIGCONT)."""

    def __init__(self, proc: subprocess.Popen, endpoint: str):
        self.proc, self.endpoint = proc, endpoint
        self.env = {**os.environ, **S3_ENV, "AWS_ENDPOINT_URL": endpoint}  # for the commands a test starts

    def hang(self) -> None:
        os.kill(self.proc.pid, signal.SIGSTOP)

    def go_on(self) -> None:
        os.kill(self.proc.pid, signal.SIGCONT)


def _start_moto(port: int) -> subprocess.Popen:
    server = Path(sys.executable).with_name("moto_server")
    proc = subprocess.Popen(
        [str(server), "-H", "127.0.0.1", "-p", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.monotonic() + 30
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return proc
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                raise RuntimeError(f"moto_server did not start on port {port}") from None
            time.sleep(0.1)


@pytest.fixture
def own_s3_server(monkeypatch):
    """An OwnS3Server with one bucket, s3://qfleet-own, this process pointed at
    it for the test (the shared s3_server is left alone), stopped at the end."""
    import fsspec
    from s3fs import S3FileSystem

    port = _free_port()
    proc = _start_moto(port)
    own = OwnS3Server(proc, f"http://127.0.0.1:{port}")
    for k, v in {**S3_ENV, "AWS_ENDPOINT_URL": own.endpoint}.items():
        monkeypatch.setenv(k, v)
    S3FileSystem.clear_instance_cache()  # a cached filesystem would still talk to the shared server
    try:
        fsspec.filesystem("s3", skip_instance_cache=True).mkdir("qfleet-own")
        yield own
    finally:
        own.go_on()
        proc.terminate()
        proc.wait(10)
        S3FileSystem.clear_instance_cache()
