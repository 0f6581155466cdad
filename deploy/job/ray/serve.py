"""`qfleet serve`'s job: a policy answering HTTP on Ray Serve (one
deployment, concurrent requests' observations gathered into one forward
pass), on an embedded Ray of its own, served until a signal. More: docs/modules.md."""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import socket
import threading
import time
import warnings
from collections.abc import AsyncIterator, Awaitable, Callable, Mapping
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import msgpack
import numpy as np
import ray
from starlette.requests import Request
from starlette.responses import Response

with warnings.catch_warnings():  # Serve's pydantic models warn of pydantic's own deprecations as they load
    warnings.simplefilter("ignore", DeprecationWarning)
    from ray import serve
    from ray.serve.schema import LoggingConfig

from common.errors import RefusedInput
from common.spaces import ObsSpec
from deploy.job.errors import InputError, JobError
from deploy.job.process.signals import Stopped, StopRequest
from deploy.job.ray.ray_session import ray_session

APP_NAME = "qfleet-policy"
JSON = "application/json"
MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack")
HEALTH_PATHS = ("/healthz", "/health")
# The body bound: max_batch observations written out as JSON at 32 bytes a value
# ("-1.2345678901234567e-05, " is 25), 8 for an image's 0-255 values, plus
# room for the rest; never over MAX_BODY_CAP (an image policy's full batch
# needs msgpack or fewer observations a request).
VALUE_BYTES, IMAGE_VALUE_BYTES, BODY_SLACK = 32, 8, 64 * 1024
MAX_BODY_CAP = 64 * 1024**2
# How long a request waits for others to join its forward pass: 0 gathers
# only what queued while the previous pass ran (none when alone, so one
# client waits for nothing; 64 clients' requests queue behind each pass).
BATCH_WAIT_S = 0.0
# Requests a replica holds at once. A forward pass is bounded by max_batch
# observations, not requests (serve.batch's batch_size_fn), so Serve's
# warning in the replica's log that max_batch_size exceeds this is moot.
MAX_ONGOING = 256
# The deployment's options besides its replicas: no access log (a line a
# request, in the replica's log file), quick health checks, and a short
# drain on the way out (replicas finish what they hold; nothing is queued long).
DEPLOYMENT: dict[str, Any] = {
    "max_ongoing_requests": MAX_ONGOING,
    "logging_config": LoggingConfig(enable_access_log=False, log_level="WARNING"),
    "health_check_period_s": 5.0,
    "graceful_shutdown_wait_loop_s": 0.5,
}
START_TIMEOUT_S = 120.0  # Serve's start and the deployment's replicas, on a loaded 2-core machine
SHUTDOWN_TIMEOUT_S = 30.0  # for the replicas to finish; past it, Ray's shutdown ends them
WATCH_EVERY_S = 5.0  # how often the command asks Serve whether its application still runs
UNANSWERED_S = 60.0  # Serve silent this long: the command fails


class ServedPolicy(Protocol):
    """What is served: deploy/tools/policy.py's Policy (the CLI hands it over;
    the job imports no tools). `batch` raises RefusedInput for observations
    it cannot take; `saved` is the SavedPolicy it was made from."""

    obs: ObsSpec
    num_actions: int
    version: int
    saved: Any

    def batch(self, obs: Any) -> tuple[np.ndarray, bool]: ...

    def q_of_input(self, x: np.ndarray) -> np.ndarray: ...


class Refusal(Exception):
    """A request answered 4xx: its status and the one-line reason sent as {"error": reason}."""

    def __init__(self, status: int, reason: str, headers: Mapping[str, str] | None = None):
        super().__init__(reason)
        self.status, self.reason, self.headers = status, reason, dict(headers or {})


@dataclass
class Answer:
    """An HTTP answer: status, body, its content type, and any other headers."""

    status: int
    body: bytes
    content_type: str = JSON
    headers: dict[str, str] = field(default_factory=dict)


def body_limit(obs: ObsSpec, max_batch: int) -> int:
    """The largest request body taken: max_batch observations in JSON, at most MAX_BODY_CAP."""
    values = 1 if obs.one_hot else math.prod(obs.obs_shape)
    per_value = IMAGE_VALUE_BYTES if obs.is_image else VALUE_BYTES
    return min(MAX_BODY_CAP, BODY_SLACK + max_batch * values * per_value)


def media_type(content_type: str | None) -> str:
    """'json' or 'msgpack' for a Content-Type header (none at all: JSON); Refusal 415 for any other."""
    kind = (content_type or "").split(";", 1)[0].strip().lower()
    if kind in ("", JSON):
        return "json"
    if kind in MSGPACK_TYPES:
        return "msgpack"
    raise Refusal(415, f"content type {kind!r}: send {JSON} or application/msgpack (application/x-msgpack)")


def _no_ext(code: int, data: bytes) -> Any:
    raise ValueError(f"msgpack extension type {code}: observations are plain numbers")


def decode_body(body: bytes, kind: str) -> Any:
    """The observations of a request body {"observations": [...]} in JSON or
    msgpack (a map, nothing else taken: no extension types, nothing
    unpickled); Refusal 400 naming what is wrong."""
    try:
        if kind == "json":
            document = json.loads(body)
        else:
            document = msgpack.unpackb(body, raw=False, strict_map_key=True, ext_hook=_no_ext)
    except RecursionError:
        raise Refusal(400, f"malformed {kind}: nested too deeply") from None
    except UnicodeDecodeError as e:
        raise Refusal(400, f"malformed {kind}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except Exception as e:  # noqa: BLE001 - json and msgpack raise many types for a bad body: all are 400
        why = str(e).splitlines()[0] if str(e) else _UNSAID.get(type(e).__name__, type(e).__name__)
        raise Refusal(400, f"malformed {kind}: {why}") from None
    if not isinstance(document, dict):
        raise Refusal(400, f'the body is a {_type_name(document)}: send a map {{"observations": [...]}}')
    if "observations" not in document:
        keys = ", ".join(repr(k) for k in list(document)[:5]) or "none"
        raise Refusal(400, f'no key "observations" in the body (keys: {keys})')
    extra = [k for k in document if k != "observations"]
    if extra:
        raise Refusal(400, f'unknown key {extra[0]!r} in the body: it holds "observations" only')
    return document["observations"]


# msgpack's errors that carry no message, in words
_UNSAID = {"FormatError": "not a msgpack document (FormatError)", "StackError": "nested too deeply (StackError)"}


def _type_name(value: Any) -> str:
    """What a decoded value is, as JSON and msgpack say it."""
    names = {dict: "map", list: "list", str: "string", bytes: "byte string", bool: "boolean", type(None): "null"}
    return names.get(type(value), "number" if isinstance(value, int | float) else type(value).__name__)


def _where_not_numbers(value: Any, path: str = "observations", depth: int = 0) -> str | None:
    """Where a nested list first stops being an array of numbers (a string,
    a null, a map, rows of different lengths, a number too large), or None."""
    if depth > 64:
        return f"{path}: nested deeper than any observation"
    if isinstance(value, list):
        kinds = {isinstance(v, list) for v in value}
        if len(kinds) > 1:
            first = next(i for i, v in enumerate(value) if isinstance(v, list) != isinstance(value[0], list))
            return f"{path}[{first}] is a {_type_name(value[first])} where {path}[0] is a {_type_name(value[0])}"
        if kinds == {True}:
            lengths = [len(v) for v in value]
            for i, n in enumerate(lengths):
                if n != lengths[0]:
                    return f"{path}[{i}] holds {n} values where {path}[0] holds {lengths[0]}"
        for i, v in enumerate(value):
            found = _where_not_numbers(v, f"{path}[{i}]", depth + 1)
            if found:
                return found
        return None
    if isinstance(value, bool):
        return None
    if isinstance(value, int | float):
        try:
            float(value)
        except OverflowError:
            return f"{path} is {str(value)[:20]}...: too large for a number"
        return None
    if value is None or isinstance(value, dict):
        return f"{path} is a {_type_name(value)}, not a number"
    shown = repr(value) if len(repr(value)) <= 40 else repr(value)[:37] + "..."
    return f"{path} is a {_type_name(value)}, {shown}, not a number"


def check_observations(policy: ServedPolicy, observations: Any, max_batch: int) -> np.ndarray:
    """A request's observations as the network's input batch (policy.batch's,
    1 <= B <= max_batch: checked once here, so the forward pass does not check
    again); Refusal 422 naming the first thing wrong (and where: observations[i][j])."""
    if not isinstance(observations, list):
        raise Refusal(422, f"observations is a {_type_name(observations)}, not a list of observations")
    if not 1 <= len(observations) <= max_batch:
        raise Refusal(422, f"a batch of {len(observations)} observations: 1 to {max_batch} in one request")
    try:
        x = np.asarray(observations)
    except (ValueError, TypeError, OverflowError):  # ragged, or numbers numpy cannot hold
        x = None
    if x is None or not (np.issubdtype(x.dtype, np.number) or x.dtype == np.bool_):
        raise Refusal(422, _where_not_numbers(observations) or "observations are not an array of numbers")
    if np.issubdtype(x.dtype, np.floating) and not np.isfinite(x).all():
        where = tuple(int(i) for i in np.argwhere(~np.isfinite(x))[0])
        value = x[where]
        raise Refusal(422, f"observations{''.join(f'[{i}]' for i in where)} is {value}: observations must be finite")
    if policy.obs.is_image:
        x = _image_values(x)
    elif policy.obs.one_hot and np.issubdtype(x.dtype, np.floating) and not np.array_equal(x, np.round(x)):
        raise Refusal(422, f"observations are indices of Discrete({policy.obs.one_hot}): whole numbers")
    try:
        with np.errstate(over="ignore"):  # a float64 beyond float32's range: refused just below
            network_input, single = policy.batch(x)
    except RefusedInput as e:  # the policy's own check (ObservationError)
        raise Refusal(422, str(e)) from None
    if single:
        batch = "(B,) of indices" if policy.obs.one_hot else "(B, " + ", ".join(map(str, policy.obs.obs_shape)) + ")"
        raise Refusal(422, f"observations of shape {x.shape} is one observation: send a batch, shape {batch}")
    if network_input.dtype == np.float32 and not np.isfinite(network_input).all():
        raise Refusal(422, "observations beyond float32's range (about 3.4e38 in magnitude)")
    return network_input


def _image_values(x: np.ndarray) -> np.ndarray:
    """An image batch as its stored values, uint8 0-255 (what the network is given)."""
    if x.dtype in (np.uint8, np.bool_):
        return x.astype(np.uint8, copy=False)
    fractional = np.issubdtype(x.dtype, np.floating) and not np.array_equal(x, np.round(x))
    if fractional or (x.size and (x.min() < 0 or x.max() > 255)):
        raise Refusal(422, "image observations are their stored values: whole numbers 0 to 255")
    return x.astype(np.uint8)


def encode(document: dict[str, Any], kind: str) -> tuple[bytes, str]:
    """(body, content type) of an answer in the request's format."""
    if kind == "msgpack":
        return msgpack.packb(document, use_bin_type=True), MSGPACK_TYPES[0]
    return json.dumps(document, separators=(",", ":"), allow_nan=False).encode(), JSON


def _error(refusal: Refusal) -> Answer:
    body = json.dumps({"error": refusal.reason}).encode()
    return Answer(refusal.status, body, JSON, refusal.headers)


@dataclass
class Counts:
    """What one replica served: requests answered with actions, their observations, forward passes, the largest."""

    requests: int = 0
    observations: int = 0
    passes: int = 0
    largest_pass: int = 0  # observations in the largest forward pass
    largest_pass_requests: int = 0  # the most requests gathered into one pass


class PolicyEndpoint:
    """The HTTP side of a served policy, without Ray: `answer(method, path,
    headers, body)` routes a request (POST / for actions, GET /healthz or
    /health), reads and checks its body (at most max_batch observations),
    and awaits `q_of` on the checked batch: the policy directly, unless a
    deployment sets its own that gathers concurrent requests.
    `q_of_batches` is the forward pass of several requests' batches at once."""

    def __init__(self, policy: ServedPolicy, max_batch: int):
        self.policy = policy
        self.max_batch = max_batch
        self.max_body = body_limit(policy.obs, max_batch)
        self.counts = Counts()
        self.q_of: Callable[[np.ndarray], Awaitable[np.ndarray]] = self._direct

    async def _direct(self, x: np.ndarray) -> np.ndarray:
        return self.q_of_batches([x])[0]

    def q_of_batches(self, batches: list[np.ndarray]) -> list[np.ndarray]:
        """Q of each request's batch, from one forward pass over them all (at most max_batch observations)."""
        sizes = [len(x) for x in batches]
        x = batches[0] if len(batches) == 1 else np.concatenate(batches)
        q = self.policy.q_of_input(x)
        c = self.counts
        c.passes += 1
        if len(x) > c.largest_pass:
            c.largest_pass = len(x)
        c.largest_pass_requests = max(c.largest_pass_requests, len(batches))
        return np.split(q, np.cumsum(sizes)[:-1])

    def health(self) -> dict[str, Any]:
        saved, policy = self.policy.saved, self.policy
        return {
            "status": "ok",
            "env": saved.config.env.id,
            "policy": saved.what,
            "policy_version": policy.version,
            "run": saved.run_dir.name,
            "observation_shape": [] if policy.obs.one_hot else list(policy.obs.obs_shape),
            "actions": policy.num_actions,
            "max_batch": self.max_batch,
            "max_body_bytes": self.max_body,
            "this_replica": asdict(self.counts),
        }

    async def answer(self, method: str, path: str, headers: Mapping[str, str], body: AsyncIterator[bytes]) -> Answer:
        try:
            return await self._answer(method.upper(), path, headers, body)
        except Refusal as refusal:
            return _error(refusal)

    async def _answer(self, method: str, path: str, headers: Mapping[str, str], body: AsyncIterator[bytes]) -> Answer:
        if path in HEALTH_PATHS:
            if method not in ("GET", "HEAD"):
                raise Refusal(405, f"{method} {path}: the health route takes GET", {"Allow": "GET, HEAD"})
            return Answer(200, json.dumps(self.health()).encode())
        if path != "/":
            raise Refusal(404, f"no route {path}: POST / with observations, GET /healthz")
        if method != "POST":
            raise Refusal(405, f'{method} /: POST {{"observations": [...]}} here', {"Allow": "POST"})
        kind = media_type(headers.get("content-type"))
        observations = decode_body(await self._read(headers, body), kind)
        x = check_observations(self.policy, observations, self.max_batch)
        q = await self.q_of(x)
        if not np.isfinite(q).all():
            raise Refusal(422, "the policy's Q-values for these observations are not finite (inputs far out of range)")
        self.counts.requests += 1
        self.counts.observations += len(x)
        document = {"actions": q.argmax(axis=1).tolist(), "q_values": q.tolist(), "policy_version": self.policy.version}
        content, content_type = encode(document, kind)
        return Answer(200, content, content_type)

    async def _read(self, headers: Mapping[str, str], body: AsyncIterator[bytes]) -> bytes:
        """The request body, refused (413) as soon as it is known to be over max_body."""
        declared = headers.get("content-length")
        if declared is not None:
            try:
                size = int(declared)
            except ValueError:
                raise Refusal(400, f"Content-Length {declared[:40]!r} is not a number") from None
            if size > self.max_body:
                raise Refusal(413, f"a body of {size:,} bytes: at most {self.max_body:,} for this policy")
        parts, total = [], 0
        async for part in body:
            total += len(part)
            if total > self.max_body:
                raise Refusal(413, f"a body over {self.max_body:,} bytes: at most {self.max_body:,} for this policy")
            parts.append(part)
        if not total:
            raise Refusal(400, 'an empty body: send {"observations": [...]}')
        return b"".join(parts)


def _rows(batches: list[np.ndarray]) -> int:
    return sum(len(x) for x in batches)


class PolicyServer:
    """A PolicyEndpoint as a Serve deployment's replica (made one in _start,
    with DEPLOYMENT's options), over the policy `make_policy` makes there:
    its concurrent requests are gathered (serve.batch, up to max_batch
    observations) into one forward pass, and split back."""

    def __init__(self, make_policy: Callable[[], ServedPolicy], max_batch: int):
        self.endpoint = PolicyEndpoint(make_policy(), max_batch)
        gather = serve.batch(max_batch_size=max_batch, batch_wait_timeout_s=BATCH_WAIT_S, batch_size_fn=_rows)
        self.endpoint.q_of = gather(self._q_of_batches)

    async def _q_of_batches(self, batches: list[np.ndarray]) -> list[np.ndarray]:
        return self.endpoint.q_of_batches(batches)

    async def __call__(self, request: Request) -> Response:
        answer = await self.endpoint.answer(request.method, request.url.path, request.headers, request.stream())
        return Response(answer.body, answer.status, answer.headers, media_type=answer.content_type)


def check_port(host: str, port: int) -> None:
    """InputError unless this machine can listen on host:port now (the port
    free, the host one of its addresses), as the proxy will: with
    SO_REUSEADDR, as uvicorn binds. Checked before Ray starts."""
    if not 1 <= port <= 65535:
        raise InputError(f"--port {port}: expected 1 to 65535")
    try:
        family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except (socket.gaierror, UnicodeError) as e:
        raise InputError(f"--host {host}: not an address of this machine ({e})") from None
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(address)
        except OSError as e:
            raise InputError(_bind_refused(host, port, e)) from None


def _bind_refused(host: str, port: int, e: OSError) -> str:
    if e.errno == errno.EADDRINUSE:
        return f"--port {port}: {host}:{port} is already in use (another server? pick another --port)"
    if e.errno == errno.EACCES:
        return f"--port {port}: not allowed to listen on {host}:{port} (ports under 1024 need privileges)"
    if e.errno == errno.EADDRNOTAVAIL:
        return f"--host {host}: not an address of this machine"
    return f"cannot listen on {host}:{port} ({e.strerror or e})"


def url_of(host: str, port: int) -> str:
    """The URL a client on this machine uses for host:port (all interfaces: loopback's)."""
    shown = {"0.0.0.0": "127.0.0.1", "": "127.0.0.1", "::": "[::1]"}.get(host, f"[{host}]" if ":" in host else host)
    return f"http://{shown}:{port}/"


@contextmanager
def _own_ray():
    """ray_session's embedded Ray, never a cluster: qfleet serve runs its own
    (a RAY_ADDRESS meant for train and resume is set aside while it starts)."""
    saved = os.environ.pop("RAY_ADDRESS", None)
    try:
        with ray_session(None):
            if saved is not None:
                os.environ["RAY_ADDRESS"] = saved
                saved = None
            yield
    finally:
        if saved is not None:
            os.environ["RAY_ADDRESS"] = saved


def serve_policy(
    make_policy: Callable[[], ServedPolicy],
    max_batch: int,
    host: str,
    port: int,
    replicas: int,
    stop: StopRequest,
    ready: Callable[[str], None],
) -> None:
    """Serve the policy `make_policy` makes (in each replica; it is pickled
    to them) on host:port with `replicas` replicas, at most max_batch
    observations a forward pass, until `stop` is set, on an embedded Ray
    started here: `ready(url)` once it answers. Serve, then Ray, shut down
    on the way out. Raises InputError (the port taken meanwhile), Stopped (a
    signal before it was ready), JobError (Serve failed).

    Every call to Serve is made on this thread, or on the watch's, which
    ends before Ray does: Serve's API starts a new, default Ray (ray.init)
    when called after ray.shutdown, which a call left running on a thread
    of its own would do."""
    logging.getLogger("ray.serve").setLevel(logging.WARNING)  # its start-up's INFO lines: ready() says it
    with _own_ray():
        stop.reinstall()  # ray.init took SIGTERM
        answering = True
        try:
            _start(make_policy, max_batch, host, port, replicas, stop)
            ready(url_of(host, port))
            _watch(stop)
        except ServeSilent:
            answering = False  # nothing more is asked of it: Ray's shutdown ends what is left
            raise
        finally:
            if answering:
                _shutdown(stop)


def _start(
    make_policy: Callable[[], ServedPolicy], max_batch: int, host: str, port: int, replicas: int, stop: StopRequest
) -> None:
    """Serve started on host:port, then the policy's application deployed
    and waited on until it runs, `stop` is set (Stopped) or START_TIMEOUT_S
    passes (JobError)."""
    cpus = float(ray.cluster_resources().get("CPU", 1.0))
    # A replica's share of the embedded Ray's CPUs: more replicas than CPUs still all start.
    deployment = serve.deployment(
        PolicyServer, num_replicas=replicas, ray_actor_options={"num_cpus": min(1.0, cpus / replicas)}, **DEPLOYMENT
    )
    if stop.is_set():  # while Ray started: Serve's start (seconds, deaf to signals) is skipped
        raise Stopped(f"stopped by {stop.signal_name or 'a signal'} while Ray Serve started")
    try:
        serve.start(proxy_location="HeadOnly", http_options={"host": host, "port": port})
    except ray.exceptions.RayTaskError as e:  # the proxy's own start: a port taken since check_port
        if "Failed to bind" in str(e):
            raise InputError(_bind_refused(host, port, OSError(errno.EADDRINUSE, "in use"))) from None
        raise JobError(f"Ray Serve did not start: {_last_line(e)}") from None
    target = serve.RunTarget(deployment.bind(make_policy, max_batch), name=APP_NAME, route_prefix="/")
    # Not waited on by Serve (serve.run would, deaf to signals): by the loop below.
    serve.run_many([target], wait_for_ingress_deployment_creation=False, wait_for_applications_running=False)
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        if stop.is_set():
            raise Stopped(f"stopped by {stop.signal_name or 'a signal'} while Ray Serve started")
        status = serve.status().applications.get(APP_NAME)
        if status is not None and status.status == "RUNNING":
            return
        if status is not None and status.status == "DEPLOY_FAILED":  # a replica's constructor raised, say
            raise JobError(f"the policy's deployment failed: {_last_line(Exception(status.message))}")
        if time.monotonic() > deadline:
            raise JobError(f"Ray Serve had not started the policy within {START_TIMEOUT_S:g}s")
        stop.requested.wait(0.1)


class ServeSilent(JobError):
    """Serve stopped answering the command (Ray's processes gone, say)."""


def _watch(stop: StopRequest) -> None:
    """Wait for `stop`; meanwhile a thread asks Serve every WATCH_EVERY_S
    whether the application still runs. JobError if it failed for good,
    ServeSilent if a call failed or Serve has not answered for UNANSWERED_S
    (Ray itself gone: such a call never returns, hence the thread). The
    thread is ended before this returns or raises, unless its call hangs."""
    answered = [time.monotonic()]
    problem: list[JobError] = []
    done = threading.Event()

    def ask() -> None:
        while not done.is_set():
            try:
                status = serve.status().applications.get(APP_NAME)
            except Exception as e:  # noqa: BLE001 - Ray's errors here are many; the user needs one line
                problem.append(ServeSilent(f"Ray Serve stopped answering ({type(e).__name__}: {_last_line(e)})"))
                return
            if status is None or status.status == "DEPLOY_FAILED":
                why = (status.message.splitlines() or ["failed"])[0] if status is not None else "it is gone"
                problem.append(JobError(f"Ray Serve stopped serving the policy: {why}"))
                return
            answered[0] = time.monotonic()
            done.wait(WATCH_EVERY_S)

    asking = threading.Thread(target=ask, name="qfleet-serve-watch", daemon=True)
    asking.start()
    try:
        while not stop.requested.wait(0.5):
            if problem:
                raise problem[0]
            if time.monotonic() - answered[0] > UNANSWERED_S:
                raise ServeSilent(f"Ray Serve has not answered for {UNANSWERED_S:g}s (Ray's processes gone?)")
    finally:
        done.set()
        asking.join(WATCH_EVERY_S)


def _shutdown(stop: StopRequest) -> None:
    """The application deleted, its replicas finishing what they hold,
    waited on for SHUTDOWN_TIMEOUT_S at most or until a second Ctrl-C;
    Serve's controller and proxy then end with the embedded Ray
    (ray_session's shutdown)."""
    try:
        serve.delete(APP_NAME, _blocking=False)
        deadline = time.monotonic() + SHUTDOWN_TIMEOUT_S
        while time.monotonic() < deadline and not stop.hurry.is_set():
            status = serve.status().applications.get(APP_NAME)
            if status is None or status.status == "NOT_STARTED":
                return
            time.sleep(0.1)
    except Exception:  # noqa: BLE001 - Serve never started, or is gone: Ray's shutdown ends the rest
        pass


def _last_line(e: BaseException) -> str:
    lines = [line for line in str(e).splitlines() if line.strip()]
    return (lines[-1] if lines else type(e).__name__)[:300]
