"""Ray for a job: an embedded local Ray started lean (only what a one-machine
job uses), or a cluster joined at an address checked first; the workers'
environment (one BLAS thread, the allocator settings) either way."""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager

import ray

from common import storage
from deploy.job.allocator import ALLOCATOR_ENV, tune_allocator
from deploy.job.errors import InputError, ResourceError

INLINE_ARGS_BYTES = 1 << 20
# An HTTP/2 client's opening (RFC 9113 3.4): the preface, then an empty SETTINGS frame.
HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"
# Worker processes use one BLAS/OpenMP thread each (2 cores, many processes),
# and glibc settings that reuse large freed buffers (deploy/job/allocator.py).
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", **ALLOCATOR_ENV}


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


# How long a cluster address may take to answer a TCP connect before the
# job is refused (nothing listening, a firewall, a typo).
ADDRESS_TIMEOUT_S = 5.0


def check_reachable(address: str, timeout_s: float = ADDRESS_TIMEOUT_S) -> None:
    """Raise ResourceError unless host:port (or ray://host:port) accepts a TCP
    connection within timeout_s. "auto" and "local" are left to Ray."""
    target = address[len("ray://") :] if address.startswith("ray://") else address
    if target in ("auto", "local") or ":" not in target:
        return
    host, _, port = target.rpartition(":")
    try:
        port_number = int(port)
    except ValueError:
        raise ResourceError(f"--address {address!r}: expected host:port or ray://host:port") from None
    try:
        with socket.create_connection((host.strip("[]"), port_number), timeout=timeout_s) as conn:
            speaks_grpc = _answers_http2(conn) if os.environ.get("RAY_USE_TLS", "0") in ("0", "") else True
    except OSError as e:
        reason = "no answer" if isinstance(e, socket.timeout) else (e.strerror or type(e).__name__)
        raise ResourceError(f"no Ray cluster answers at {address} ({reason} within {timeout_s:.0f}s)") from None
    if not speaks_grpc:
        raise ResourceError(
            f"{address} accepts connections but is not a Ray cluster (no gRPC answer within {timeout_s:.0f}s): "
            "is this the head's GCS port (6379 by default) or, with ray://, its client port (10001)?"
        )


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


@contextmanager
def ray_session(address: str | None) -> Iterator[None]:
    """Connect to `address` (or RAY_ADDRESS), else start an embedded local Ray.

    A Ray already initialised in this process (a test fixture) is used as it
    is and left running; one started here is shut down on the way out.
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
        check_reachable(address)
        try:
            ray.init(
                address=address,
                runtime_env={"env_vars": {**WORKER_ENV, **storage.endpoint_environment()}},
                logging_level=logging.WARNING,
                log_to_driver=worker_logs_to_terminal(),
            )
        except Exception as e:  # noqa: BLE001 - Ray raises many types here; the user needs one line
            first = (str(e).strip().splitlines() or [""])[0][:200]
            raise ResourceError(f"cannot join the Ray cluster at {address}: {type(e).__name__}: {first}") from None
    else:
        use_worker_env_here()
        with _minimal_ray_agents(), _lean_ray_head():
            _init_embedded()
    try:
        yield
    finally:
        ray.shutdown()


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
    before qfleet's one; its logs stay on disk in Ray's session directory
    (/tmp/ray/session_latest/logs on this machine), and what matters reaches
    the driver anyway (counters, errors, summary.json)."""
    return os.environ.get("QFLEET_WORKER_LOGS", "") == "1"


def _init_embedded() -> None:
    ray.init(
        log_to_driver=worker_logs_to_terminal(),
        num_cpus=max(2, os.cpu_count() or 2),
        include_dashboard=False,  # and the dashboard's server would bind 127.0.0.1 only
        dashboard_host="127.0.0.1",
        object_store_memory=256 * 1024**2,
        logging_level=logging.WARNING,
        # A collector's chunk (49 bytes a transition) travels inline in the
        # call up to this size, skipping the object store's extra steps
        # (docs/DESIGN.md, chunks). A cluster sets RAY_max_direct_call_object_size.
        _system_config={"max_direct_call_object_size": INLINE_ARGS_BYTES},
    )
