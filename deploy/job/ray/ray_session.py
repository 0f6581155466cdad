"""Ray for a job: an embedded local Ray started lean (only what a one-machine
job uses) and private (its files in a 0700 directory of its own, every port on
loopback), or a cluster joined under one deadline at an address checked
first; the workers' environment (one BLAS thread, the allocator settings)
either way."""

from __future__ import annotations

import logging
import os
import shutil
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import ray

from common import storage
from common.terminal import SurvivingStream
from deploy.job.errors import InputError, ResourceError
from deploy.job.process.session import RAY_DIR_PREFIX, worker_logs_wanted
from deploy.job.process.signals import Stopped, StopRequest, hangup_held, interruptible
from deploy.job.ray.allocator import ALLOCATOR_ENV, tune_allocator

INLINE_ARGS_BYTES = 1 << 20
# An HTTP/2 client's opening (RFC 9113 3.4): the preface, then an empty SETTINGS frame.
HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"
# Worker processes use one BLAS/OpenMP thread each (2 cores, many processes),
# and glibc settings that reuse large freed buffers (deploy/job/ray/allocator.py).
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", **ALLOCATOR_ENV}
LOOPBACK = "127.0.0.1"
# How long joining a cluster may take in all (`--connect-timeout`): the
# address checked, then ray.init, which on its own retries for minutes.
CONNECT_TIMEOUT_S = 30.0
# The most a TCP connect, then the HTTP/2 answer to it, may take of that: a
# cluster's GCS accepts and answers at once; past this it is not one.
ADDRESS_TIMEOUT_S = 5.0
# The longest Unix socket path Linux takes (sun_path, 108 bytes with the NUL),
# and the longest Ray puts under its temp dir: the session directory (named
# after the date, the time and the driver's pid), then its plasma store's socket.
UNIX_SOCKET_PATH_MAX = 107
RAY_SOCKET_TAIL = len("/ray/session_2026-01-01_00-00-00_000000_4194304/sockets/plasma_store.99")
# mkdtemp adds 8 characters; deploy/job/process/session.py's reaper removes such a directory a SIGKILLed driver left.
PRIVATE_DIR_PREFIX = RAY_DIR_PREFIX
_private: Path | None = None  # the embedded Ray's private directory while it runs (record_session notes it)


def private_dir() -> Path | None:
    """The private directory of the embedded Ray this process runs, if any."""
    return _private


class InsecureRayError(InputError):
    """Asked to run Ray with token authentication turned off."""


def use_worker_env_here() -> None:
    """One BLAS/OpenMP thread in this process and, through the raylet it
    starts, in every local worker: cheaper than a runtime_env, which keeps Ray
    from using its prestarted workers. Set before any thread imports torch.
    This process's allocator, already running, is tuned directly."""
    for name, value in WORKER_ENV.items():
        os.environ.setdefault(name, value)
    tune_allocator()


# Addresses check_address found to be Ray's in this process, each with the
# deadline (time.monotonic) its --connect-timeout set: the join is held to it.
_checked: dict[str, float] = {}


def check_address(address: str | None, local: bool, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """The CLI's check of a job's cluster address, before anything of the run
    is made: --address with --local (which runs no Ray) refused, then
    `address` (or RAY_ADDRESS) checked by check_reachable within timeout_s.
    Raises RefusedInput (InputError, ResourceError)."""
    if local:
        if address:
            raise InputError("--local runs every component in this process, without Ray: it takes no --address")
        return
    if not (0 < timeout_s < float("inf")):
        raise InputError(f"--connect-timeout {timeout_s:g}: expected a number of seconds more than 0")
    address = address or os.environ.get("RAY_ADDRESS")
    if address:
        deadline = time.monotonic() + timeout_s
        check_reachable(address, timeout_s)
        _checked[address] = deadline  # ray_session's join does not check it again, and ends by the same deadline


def check_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Raise ResourceError unless a Ray cluster answers at host:port (its GCS)
    or ray://host:port (its client server) within timeout_s in all: a TCP
    connect, an HTTP/2 answer to it (each within ADDRESS_TIMEOUT_S), then a
    call of Ray's own, answered. "auto" and "local" are left to Ray."""
    deadline = time.monotonic() + timeout_s
    client = address.startswith("ray://")
    target = address[len("ray://") :] if client else address
    if target in ("auto", "local") or ":" not in target:
        return
    host, _, port = target.rpartition(":")
    try:
        port_number = int(port)
    except ValueError:
        raise ResourceError(f"--address {address!r}: expected host:port or ray://host:port") from None
    step_s = min(ADDRESS_TIMEOUT_S, timeout_s)
    try:
        with socket.create_connection((host.strip("[]"), port_number), timeout=step_s) as conn:
            conn.settimeout(max(0.01, min(step_s, deadline - time.monotonic())))
            speaks_grpc = _answers_http2(conn) if not _ray_uses_tls() else True
    except OSError as e:
        reason = "no answer" if isinstance(e, socket.timeout) else (e.strerror or type(e).__name__)
        raise ResourceError(f"no Ray cluster answers at {address} ({reason} within {step_s:g}s)") from None
    if not speaks_grpc:
        raise ResourceError(_not_ray(address, f"no gRPC answer within {step_s:g}s"))
    refusal = _ray_call_refused(target, client, max(0.01, deadline - time.monotonic()))
    if refusal is not None:
        raise ResourceError(_not_ray(address, refusal))


def _not_ray(address: str, why: str) -> str:
    return (
        f"{address} accepts connections but is not a Ray cluster ({why}): "
        "is this the head's GCS port (6379 by default) or, with ray://, its client port (10001)?"
    )


def _ray_uses_tls() -> bool:
    return os.environ.get("RAY_USE_TLS", "0").lower() in ("1", "true")


def _answers_http2(conn: socket.socket) -> bool:
    """Whether the server on `conn` answers as gRPC does (Ray's GCS and its
    client server both are): its first frame is HTTP/2 SETTINGS (type 4). A
    port that is something else (a web server, a database) says otherwise
    or nothing, where ray.init would hang for 30-40 s."""
    try:
        conn.sendall(HTTP2_PREFACE)
        head = b""
        while len(head) < 9:
            part = conn.recv(9 - len(head))
            if not part:
                return False
            head += part
    except OSError:  # timed out, or reset
        return False
    return head[3] == 0x04


def _ray_call_refused(target: str, client: bool, timeout_s: float) -> str | None:
    """None if the gRPC server at `target` answers a call only Ray serves,
    within timeout_s: the GCS's GetClusterId (what a driver asks first) or,
    for a client server, the PING that Ray's client sends first. Sent without
    a token: an UNAUTHENTICATED answer is Ray's too (the token is ray.init's
    to check, and its refusal says what to do). Otherwise why not, in words:
    a port that speaks HTTP/2 and then nothing, where ray.init would retry
    for minutes, or some other gRPC service (UNIMPLEMENTED)."""
    import grpc  # type: ignore[import-untyped]  # no stubs installed (types-grpcio is in no extra)

    if _ray_uses_tls():
        from ray._common.tls_utils import load_certs_from_env

        chain, key, ca = load_certs_from_env()
        credentials = grpc.ssl_channel_credentials(certificate_chain=chain, private_key=key, root_certificates=ca)
        channel = grpc.secure_channel(target, credentials)
    else:
        channel = grpc.insecure_channel(target)
    try:
        if client:
            from ray.core.generated import ray_client_pb2, ray_client_pb2_grpc

            # protobuf builds these classes as the module loads: mypy sees none of them
            ping_type = ray_client_pb2.ClusterInfoType.PING  # type: ignore[attr-defined]
            ping = ray_client_pb2.ClusterInfoRequest(type=ping_type)  # type: ignore[attr-defined]
            ray_client_pb2_grpc.RayletDriverStub(channel).ClusterInfo(ping, timeout=timeout_s)
        else:
            from ray.core.generated import gcs_service_pb2, gcs_service_pb2_grpc

            request = gcs_service_pb2.GetClusterIdRequest()  # type: ignore[attr-defined]  # protobuf-built too
            gcs_service_pb2_grpc.NodeInfoGcsServiceStub(channel).GetClusterId(request, timeout=timeout_s)
    except grpc.RpcError as e:
        code = e.code() if isinstance(e, grpc.Call) else None
        if code == grpc.StatusCode.UNAUTHENTICATED:
            return None
        if code == grpc.StatusCode.DEADLINE_EXCEEDED:
            return f"no answer to a Ray call within {timeout_s:.0f}s"
        return f"a Ray call answered {code.name if code is not None else type(e).__name__}"
    finally:
        channel.close()
    return None


@contextmanager
def ray_session(
    address: str | None, connect_timeout_s: float = CONNECT_TIMEOUT_S, stop: StopRequest | None = None
) -> Iterator[None]:
    """Join the cluster at `address` (or RAY_ADDRESS) within connect_timeout_s,
    else start an embedded local Ray, private and on loopback.

    A Ray already initialised in this process (a test fixture) is used as it
    is and left running; one started here is shut down on the way out. A
    join gives up at once when `stop` is set (signals.Stopped).
    """
    if ray.is_initialized():
        yield
        return
    if os.environ.get("RAY_AUTH_MODE", "").lower() == "disabled":
        raise InsecureRayError(
            "RAY_AUTH_MODE=disabled: qfleet never runs Ray without token authentication "
            "(anyone who reaches its ports could run code); unset it"
        )
    address = address or os.environ.get("RAY_ADDRESS")
    if address:
        _join(address, connect_timeout_s, stop)
        try:
            yield
        finally:
            ray.shutdown()
        return
    use_worker_env_here()
    with _private_ray_dir() as ray_dir:
        try:
            # hangup_held: Ray's processes start with SIGHUP blocked, so a closed terminal is the driver's to handle.
            with _minimal_ray_agents(), _lean_ray_head(), _on_loopback(), hangup_held():
                _init_embedded(str(ray_dir))
            _make_private(ray_dir)
            yield
        finally:
            ray.shutdown()


def _join(address: str, timeout_s: float, stop: StopRequest | None = None) -> None:
    """Join the cluster at `address` within timeout_s in all, or raise
    ResourceError: the address checked, then ray.init in a thread of its own,
    waited for until the deadline. ray.init cannot be interrupted (its C++
    client retries for minutes: a GCS that answered but whose node address
    this machine cannot reach, a cluster that stalls mid-join); past the
    deadline it is left behind, a daemon thread, which the process's exit
    ends. Nothing of this process's Ray exists yet to shut down."""
    began, given_s = time.monotonic(), timeout_s
    if address in _checked:  # the CLI checked it (check_address): what is left of that deadline
        timeout_s = max(0.0, _checked[address] - began)
    else:
        interruptible(lambda: check_reachable(address, timeout_s), stop, f"checking {address}")
    outcome: list[BaseException | None] = []

    def join() -> None:
        try:
            ray.init(
                address=address,
                runtime_env={"env_vars": {**WORKER_ENV, **storage.endpoint_environment()}},
                logging_level=logging.WARNING,
                log_to_driver=worker_logs_to_terminal(),
            )
            outcome.append(None)
        except Exception as e:  # noqa: BLE001 - handed to the waiting thread, which words it
            outcome.append(e)

    joining = threading.Thread(target=join, name="qfleet-ray-join", daemon=True)
    with _output_withheld_from(joining):
        joining.start()
        while joining.is_alive() and time.monotonic() - began < timeout_s:
            if stop is not None and stop.is_set():
                raise Stopped(f"stopped by {stop.signal_name or 'a signal'} while joining the Ray cluster at {address}")
            joining.join(min(0.1, max(0.0, timeout_s - (time.monotonic() - began))))
    if not outcome:
        raise ResourceError(
            f"cannot join the Ray cluster at {address}: it answered, but ray.init had not connected within "
            f"{given_s:g}s (--connect-timeout); can this machine reach the cluster's nodes at their own addresses?"
        )
    error = outcome[0]
    if error is not None:  # Ray raises many types here; the user needs one line
        first = (str(error).strip().splitlines() or [""])[0][:200]
        raise ResourceError(f"cannot join the Ray cluster at {address}: {type(error).__name__}: {first}") from None


@contextmanager
def _output_withheld_from(thread: threading.Thread) -> Iterator[None]:
    """This process's stderr (file descriptor 2) to /dev/null while `thread`
    runs ray.init to join a cluster, unless QFLEET_WORKER_LOGS=1: Ray's C++
    client writes its retries there ("Failed to connect to GCS at address
    ... within 5 seconds", and more every few seconds), which no logging
    setting reaches, and ray.init off the main thread warns that it set no
    SIGTERM handler (the CLI's own is in place). What fails comes back as
    one line. A thread still joining on the way out is left writing to
    /dev/null for the rest of the process; this process's own output
    (sys.stderr) goes on to the real stderr through a copy of it."""
    if worker_logs_to_terminal():
        yield
        return
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to withhold
        yield
        return
    sink = os.open(os.devnull, os.O_WRONLY)
    os.dup2(sink, 2)
    os.close(sink)
    try:
        yield
    finally:
        sys.stderr.flush()  # what Python buffered meanwhile goes where it was written: nowhere
        if thread.is_alive():  # sys.stderr from now on: a copy of the real one, fd 2 left to Ray
            encoding = getattr(sys.stderr, "encoding", None) or "utf-8"
            # Wrapped as the CLI wraps its own (common/terminal.py): a closed pipe stays harmless.
            sys.stderr = SurvivingStream(open(saved, "w", buffering=1, encoding=encoding, errors="backslashreplace"))
        else:
            os.dup2(saved, 2)
            os.close(saved)


@contextmanager
def _private_ray_dir() -> Iterator[Path]:
    """Where the embedded Ray keeps its files (sockets, logs, spilled
    objects): DIR/ray, DIR a fresh directory of mode 0700 made here
    (tempfile.mkdtemp) under RAY_TMPDIR or the system's temp dir. Ray's own
    default, /tmp/ray, is mode 0777 without the sticky bit: another local
    user could move the raylet's socket there and freeze the job. A temp dir
    too long for the sockets' paths (UNIX_SOCKET_PATH_MAX) falls back to
    /tmp. DIR is removed once Ray is shut down, workers' logs included,
    unless QFLEET_WORKER_LOGS=1 (the switch for seeing what Ray's workers
    say), which keeps it and says where it is."""
    base = os.path.abspath(os.environ.get("RAY_TMPDIR") or tempfile.gettempdir())
    if len(os.fsencode(base)) + len(f"/{PRIVATE_DIR_PREFIX}12345678") + RAY_SOCKET_TAIL > UNIX_SOCKET_PATH_MAX:
        base = "/tmp"
    try:
        private = Path(tempfile.mkdtemp(prefix=PRIVATE_DIR_PREFIX, dir=base))
    except OSError as e:
        raise ResourceError(f"cannot make a private directory for Ray in {base}: {e.strerror}") from None
    global _private
    _private = private
    keep = worker_logs_to_terminal()
    if keep:
        print(f"Ray's files (kept: QFLEET_WORKER_LOGS=1): {private / 'ray' / 'session_latest'}", file=sys.stderr)
    try:
        yield private / "ray"
    finally:
        _private = None
        if not keep:
            shutil.rmtree(private, ignore_errors=True)


def _make_private(ray_dir: Path) -> None:
    """Ray makes its temp dir and session directory mode 0777 (for the other
    users of a shared /tmp/ray); inside the 0700 directory made for them
    nobody else could enter them anyway, and here they are made 0700 too."""
    for path in (ray_dir, *ray_dir.iterdir()):
        if path.is_dir() and not path.is_symlink():  # session_latest is a link to the session's
            path.chmod(0o700)


@contextmanager
def _on_loopback() -> Iterator[None]:
    """Let the embedded Ray's node address be 127.0.0.1, as _init_embedded
    asks: its GCS, raylet, workers and agents bind to loopback only when it
    is (every port: GCS, node and object managers, each worker's, the
    dashboard and runtime env agents'), and to every interface otherwise.
    ray.init replaces a loopback address by this machine's own, for other
    machines to reach (ray._private.services.resolve_ip_for_localhost,
    pinned with ray==2.61.0); an embedded job has no other machines, so for
    its start that replacement is skipped. Where the name is absent, nothing
    changes."""
    import ray._private.services as ray_services

    resolve = getattr(ray_services, "resolve_ip_for_localhost", None)
    if resolve is None:
        yield
        return
    ray_services.resolve_ip_for_localhost = lambda host: host
    try:
        yield
    finally:
        ray_services.resolve_ip_for_localhost = resolve


@contextmanager
def _minimal_ray_agents() -> Iterator[None]:
    """Start the embedded Ray's dashboard agent in Ray's own minimal mode.

    Ray runs the full agent (an HTTP server, metrics, aiohttp and the rest,
    about 80 MB and a second of start-up on 2 cores) whenever ray[default]'s
    packages import, which they do once the `cluster` extra is installed. An
    embedded job starts no dashboard and uses nothing of that agent, so for
    its start Ray is told those packages are missing, as with the plain
    `ray` package: ray.init + a first task took a median 3.1 s against 4.3 s
    (4 starts each, interleaved), and the default job's peak went from about
    1,140 to 1,070-1,110 MB. Ray decides it in one function of its own
    (ray._private.utils.get_dashboard_dependency_error); where it is absent,
    nothing changes."""
    import ray._private.utils as ray_utils

    original = getattr(ray_utils, "get_dashboard_dependency_error", None)
    if original is None:
        yield
        return
    ray_utils.get_dashboard_dependency_error = lambda: ImportError("qfleet: an embedded job needs no dashboard")
    try:
        yield
    finally:
        ray_utils.get_dashboard_dependency_error = original


@contextmanager
def _lean_ray_head() -> Iterator[None]:
    """Start the embedded Ray without three head processes a one-machine job
    never uses: the autoscaler's monitor (nothing to scale), the log monitor
    (it only forwards worker output to the terminal, off unless
    QFLEET_WORKER_LOGS=1; the workers' logs are written to disk without it)
    and the API server behind the dashboard, `ray job submit` and the state
    API (none of which an embedded job serves; a cluster's head keeps all
    three). Measured side by side (ray.init with an actor, 2 starts each):
    about 295 MB less summed RSS (459 against 755 MB of Ray's processes).
    Ray has no ray.init argument for them, so the parameters it builds are
    amended as it builds them (ray._private, pinned with ray==2.61.0; where
    those names are absent, nothing changes)."""
    import ray._private.node as ray_node
    import ray._private.parameter as ray_parameter

    params_init = getattr(ray_parameter.RayParams, "__init__", None)
    start_api_server = getattr(ray_node.Node, "start_api_server", None)
    if params_init is None or start_api_server is None:
        yield
        return
    keep_log_monitor = worker_logs_to_terminal()

    def lean_params(self, *args, **kwargs):
        params_init(self, *args, **kwargs)
        self.no_monitor = True
        if not keep_log_monitor:
            self.include_log_monitor = False

    ray_parameter.RayParams.__init__ = lean_params  # type: ignore[method-assign]  # a patch of Ray's own
    ray_node.Node.start_api_server = lambda self, **kwargs: None  # type: ignore[method-assign]  # a patch of Ray's own
    try:
        yield
    finally:
        ray_parameter.RayParams.__init__ = params_init  # type: ignore[method-assign]  # a patch of Ray's own
        ray_node.Node.start_api_server = start_api_server  # type: ignore[method-assign]  # a patch of Ray's own


def worker_logs_to_terminal() -> bool:
    """Whether Ray's workers' output reaches this terminal: only with
    QFLEET_WORKER_LOGS=1. Otherwise a worker that crashes (an env module it
    cannot import: SIGABRT, "Fatal Python error") prints dozens of lines
    before qfleet's one; its logs stay on disk in the embedded Ray's session
    directory while the job runs (DIR/ray/session_latest/logs, DIR the
    private $TMPDIR/qfleet-ray-XXXXXXXX of _private_ray_dir, removed at the end;
    QFLEET_WORKER_LOGS=1 keeps it), and what matters reaches the driver
    anyway (counters, errors, summary.json)."""
    return worker_logs_wanted()


def _init_embedded(temp_dir: str | None = None) -> None:
    """ray.init of the embedded Ray, its files in temp_dir (_private_ray_dir's; None: Ray's own default)."""
    ray.init(
        log_to_driver=worker_logs_to_terminal(),
        num_cpus=max(2, os.cpu_count() or 2),
        include_dashboard=False,  # and the dashboard's server would bind 127.0.0.1 only
        dashboard_host=LOOPBACK,
        _node_ip_address=LOOPBACK,  # every port on loopback (_on_loopback)
        _temp_dir=temp_dir,
        object_store_memory=256 * 1024**2,
        logging_level=logging.WARNING,
        # A collector's chunk (49 bytes a transition) travels inline in the
        # call up to this size, skipping the object store's extra steps
        # (docs/DESIGN.md, chunks). A cluster sets RAY_max_direct_call_object_size.
        _system_config={"max_direct_call_object_size": INLINE_ARGS_BYTES},
    )
