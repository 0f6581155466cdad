"""Nobody without the token gets in, and nobody else gets near: Ray's token
authentication stays on, and the embedded Ray listens on loopback only, its
files in a directory no other user can enter."""

from __future__ import annotations

import ipaddress
import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import grpc
import psutil
import pytest
import ray
import waiting
from ray.core.generated import gcs_service_pb2, gcs_service_pb2_grpc

from deploy.job.ray import ray_session as rs
from deploy.job.ray.ray_session import InsecureRayError, ray_session


def test_a_client_without_the_token_is_refused(ray_local):
    gcs = ray.get_runtime_context().gcs_address
    request = gcs_service_pb2.GetClusterIdRequest()
    # A bare gRPC channel: no token (Ray's own channels add it).
    with grpc.insecure_channel(gcs) as bare, pytest.raises(grpc.RpcError) as refused:
        gcs_service_pb2_grpc.NodeInfoGcsServiceStub(bare).GetClusterId(request, timeout=10)
    assert refused.value.code() == grpc.StatusCode.UNAUTHENTICATED
    assert "Authentication token is missing or incorrect" in refused.value.details()
    from ray._private.grpc_utils import init_grpc_channel

    with init_grpc_channel(gcs) as with_token:  # the same call with the token is answered: the token is what counts
        assert gcs_service_pb2_grpc.NodeInfoGcsServiceStub(with_token).GetClusterId(request, timeout=10).cluster_id


def test_qfleet_refuses_to_start_ray_without_authentication(monkeypatch):
    if ray.is_initialized():  # ray_session reuses a running Ray; this check is for a fresh start
        monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setenv("RAY_AUTH_MODE", "disabled")
    try:
        with ray_session(None):
            raise AssertionError("started Ray with authentication disabled")
    except InsecureRayError as e:
        assert "RAY_AUTH_MODE=disabled" in str(e)


def is_loopback(ip: str) -> bool:
    """127.0.0.0/8 or ::1; also ::ffff:127.0.0.1, how an IPv6 socket bound to 127.0.0.1 (gRPC's, in Ray) is shown."""
    address = ipaddress.ip_address(ip.split("%")[0])
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        address = address.ipv4_mapped
    return address.is_loopback


def listening(root: psutil.Process) -> list[tuple[str, str, int]]:
    """(process name, address, port) of every TCP socket listening in root's process tree."""
    found = []
    for proc in [root, *root.children(recursive=True)]:
        try:
            name = proc.name()
            found += [
                (name, c.laddr.ip, c.laddr.port)
                for c in proc.net_connections(kind="tcp")
                if c.status == psutil.CONN_LISTEN
            ]
        except psutil.NoSuchProcess:  # a worker that ended meanwhile
            pass
    return found


def session_dir(root: psutil.Process) -> Path | None:
    """The Ray session directory of root's tree, from its GCS server's command line (--log_dir=SESSION/logs)."""
    for proc in root.children(recursive=True):
        try:
            logs = [a.split("=", 1)[1] for a in proc.cmdline() if a.startswith("--log_dir=")]
        except psutil.Error:
            continue
        if logs:
            return Path(logs[0]).parent
    return None


def mode(path: Path) -> int:
    return stat.S_IMODE(path.lstat().st_mode)


def test_a_default_jobs_ray_listens_on_loopback_only_and_keeps_its_files_private(tmp_path):
    """Must show 2 of issue 32: the embedded Ray of `qfleet train` (the default
    job: collectors, shards, the learner in the driver), every port of it."""
    out = tmp_path / "run"
    with open(tmp_path / "stderr", "w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", "train", "--out", str(out), "--set", "run.target_return=1e9"]
            + ["--set", "run.max_wall_s=120"],
            stdout=subprocess.DEVNULL,
            stderr=err,
        )
    try:
        metrics = out / "metrics.jsonl"
        waiting.wait_until(
            lambda: metrics.exists() and metrics.read_text().count("charts/learner_updates") >= 2, 120, "training"
        )
        driver = psutil.Process(proc.pid)
        sockets = listening(driver)
        session = session_dir(driver)
        assert session is not None and session.name.startswith("session_")
        ray_dir, private = session.parent, session.parent.parent
        modes = mode(session), mode(ray_dir), mode(private)
        print(f"\n{len(sockets)} listening sockets: {sorted(sockets)}\nsession directory: {session} {modes}")
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, (tmp_path / "stderr").read_text()[-3000:]
    assert json.loads((out / "summary.json").read_text())["env_steps"] > 0
    names = {name for name, _, _ in sockets}
    assert {"gcs_server", "raylet"} <= names and len(sockets) >= 6, sockets  # Ray's, the driver's, its workers'
    assert [s for s in sockets if not is_loopback(s[1])] == []
    assert private.name.startswith(rs.PRIVATE_DIR_PREFIX) and private.parent == Path(tempfile.gettempdir())
    assert modes == (0o700, 0o700, 0o700)
    assert not private.exists()  # removed at the end, the workers' logs with it


@pytest.fixture
def short_tmp():
    """A temp dir short enough for Ray's socket paths (pytest's own tmp_path is not)."""
    path = Path(tempfile.mkdtemp(prefix="q", dir="/tmp"))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def test_the_private_directory_is_removed_unless_worker_logs_are_asked_for(monkeypatch, short_tmp, capsys):
    monkeypatch.setenv("RAY_TMPDIR", str(short_tmp))
    monkeypatch.delenv("QFLEET_WORKER_LOGS", raising=False)
    with rs._private_ray_dir() as ray_dir:
        assert ray_dir.parent.parent == short_tmp and mode(ray_dir.parent) == 0o700
        (ray_dir / "session_x" / "logs").mkdir(parents=True)  # as Ray fills it
    assert not ray_dir.parent.exists()
    assert capsys.readouterr().err == ""

    monkeypatch.setenv("QFLEET_WORKER_LOGS", "1")
    with rs._private_ray_dir() as kept:
        (kept / "session_x" / "logs").mkdir(parents=True)
    assert (kept / "session_x" / "logs").is_dir()
    assert capsys.readouterr().err == f"Ray's files (kept: QFLEET_WORKER_LOGS=1): {kept / 'session_latest'}\n"


def test_a_temp_dir_too_long_for_rays_sockets_falls_back_to_tmp(monkeypatch, tmp_path):
    """Ray's socket paths (session, then sockets/plasma_store) must fit Linux's 107 bytes."""
    long = tmp_path / ("d" * 60)
    long.mkdir()
    monkeypatch.setenv("RAY_TMPDIR", str(long))
    monkeypatch.delenv("QFLEET_WORKER_LOGS", raising=False)
    with rs._private_ray_dir() as ray_dir:
        assert ray_dir.parent.parent == Path("/tmp") and mode(ray_dir.parent) == 0o700
        socket = (
            ray_dir / f"session_{time.strftime('%Y-%m-%d_%H-%M-%S')}_000000_4194304" / "sockets" / "plasma_store.99"
        )
        assert len(os.fsencode(socket)) <= rs.UNIX_SOCKET_PATH_MAX
    assert not ray_dir.parent.exists()
