"""`qfleet serve` as a user runs it: the real command on a free port, asked by curl and by
http.client (JSON, msgpack, malformed bodies, 64 concurrent keep-alive clients), then
SIGTERM: exit 0 and none of its Ray processes left. One server for the module."""

from __future__ import annotations

import http.client
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import psutil
import pytest
from waiting import wait_until

from deploy.tools.policy import MAX_BATCH, Policy, load_policy

ROOT = Path(__file__).resolve().parents[2]
RUN = ROOT / "tests" / "data" / "cartpole-policy"  # a solved CartPole-v1 run's best policy (make-cartpole-policy.sh)
START_TIMEOUT_S = 120


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "deploy.cli", "serve", *args]


class Server:
    def __init__(self, proc: subprocess.Popen, port: int):
        self.proc, self.port = proc, port
        self.url = f"http://127.0.0.1:{port}/"

    def ask(self, method: str, path: str, body=None, headers=None, chunked: bool = False):
        """(status, headers, body) of one request on a new connection."""
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=30)
        try:
            conn.request(method, path, body, headers or {}, encode_chunked=chunked)
            response = conn.getresponse()
            return response.status, dict(response.getheaders()), response.read()
        finally:
            conn.close()

    def health(self) -> dict:
        status, _, body = self.ask("GET", "/healthz")
        assert status == 200, body
        return json.loads(body)


def _healthy(server: Server) -> bool:
    if server.proc.poll() is not None:
        pytest.fail(f"qfleet serve exited {server.proc.returncode}: {server.proc.stderr.read()}")
    try:
        return server.ask("GET", "/healthz")[0] == 200
    except OSError:
        return False


@pytest.fixture(scope="module")
def server():
    port = free_port()
    proc = subprocess.Popen(
        serve_command(str(RUN), "--port", str(port)), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    running = Server(proc, port)
    try:
        wait_until(lambda: _healthy(running), START_TIMEOUT_S, "qfleet serve's health route", poll_s=0.25)
        yield running
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()


@pytest.fixture(scope="module")
def policy() -> Policy:
    return Policy(load_policy(RUN))


def observations(n: int, seed: int = 0) -> np.ndarray:
    """n CartPole-v1 observations as its episodes visit them (random actions, seeded)."""
    import gymnasium as gym

    env, rng, seen = gym.make("CartPole-v1"), np.random.default_rng(seed), []
    obs, _ = env.reset(seed=seed)
    while len(seen) < n:
        seen.append(obs)
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(2)))
        if terminated or truncated:
            obs, _ = env.reset(seed=int(rng.integers(2**31)))
    return np.asarray(seen, dtype=np.float32).round(6)


def q_tolerance(q: np.ndarray) -> float:
    """float32's rounding in one forward pass, which another batch's BLAS kernel orders differently:
    a few float32 epsilons of the largest Q (CartPole's reach 100), not of each value."""
    return float(2e-6 * max(1.0, np.abs(q).max()))


def assert_right(policy: Policy, obs: np.ndarray, answer: dict) -> None:
    """The policy's own actions (either of two Q-values within 1e-5 of each other) and Q-values."""
    q = policy.q_values(obs)
    got_q = np.asarray(answer["q_values"], dtype=np.float32)
    np.testing.assert_allclose(got_q, q, rtol=1e-5, atol=q_tolerance(q))
    actions = np.asarray(answer["actions"])
    best = q.max(axis=1)
    assert np.all(q[np.arange(len(q)), actions] >= best - q_tolerance(q)), (actions, policy.act(obs))
    assert answer["policy_version"] == policy.version


def test_it_said_where_it_serves_and_its_health_names_the_policy(server, policy):
    health = server.health()
    assert health["env"] == "CartPole-v1" and health["policy_version"] == policy.version
    assert health["policy"] == policy.saved.what and health["observation_shape"] == [4] and health["actions"] == 2
    assert server.ask("GET", "/health")[0] == 200
    ready = server.proc.stdout.readline()
    assert server.url in ready and "curl" in ready and f"policy_version {policy.version}," in ready


def test_curl_gets_the_policys_actions_for_a_batch_of_32(server, policy, tmp_path):
    obs = observations(32)
    body = tmp_path / "obs.json"
    body.write_text(json.dumps({"observations": obs.tolist()}))
    out = subprocess.run(
        [
            "curl",
            "-sS",
            "-H",
            "Content-Type: application/json",
            "--data-binary",
            f"@{body}",
            "-w",
            "\n%{http_code}",
            server.url,
        ],
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    ).stdout
    answer, status = out.rsplit("\n", 1)
    assert status == "200", answer
    answer = json.loads(answer)
    assert answer["actions"] == policy.act(obs).tolist()
    assert_right(policy, obs, answer)


@pytest.mark.parametrize("content_type", ["application/msgpack", "application/x-msgpack"])
def test_a_msgpack_request_gets_a_msgpack_answer(server, policy, content_type):
    obs = observations(5, seed=1)
    status, headers, body = server.ask(
        "POST", "/", msgpack.packb({"observations": obs.tolist()}), {"Content-Type": content_type}
    )
    assert status == 200 and headers["content-type"] == "application/msgpack"
    answer = msgpack.unpackb(body, raw=False)
    assert set(answer) == {"actions", "q_values", "policy_version"}
    assert_right(policy, obs, answer)


def _json(obs) -> bytes:
    return json.dumps({"observations": obs}).encode()


ZEROS = [0.0] * 4
JSON_TYPE = {"Content-Type": "application/json"}
MALFORMED = {  # name: (method, path, body, headers, status, what the reason names)
    "malformed JSON": ("POST", "/", b'{"observations": [[0.1,', JSON_TYPE, 400, "malformed json"),
    "not UTF-8": ("POST", "/", b"\xff\xfe\xfa", JSON_TYPE, 400, "UTF-8"),
    "a JSON list, not a map": ("POST", "/", b"[[0.0]]", JSON_TYPE, 400, "send a map"),
    "missing key": ("POST", "/", b'{"obs": [[0.0]]}', JSON_TYPE, 400, "'obs'"),
    "an unknown key": ("POST", "/", b'{"observations": [[0.0]], "epsilon": 0.1}', JSON_TYPE, 400, "'epsilon'"),
    "empty body": ("POST", "/", b"", JSON_TYPE, 400, "empty body"),
    "wrong shape": ("POST", "/", _json([[0.0, 1.0, 2.0]]), JSON_TYPE, 422, "(1, 3)"),
    "one observation, not a batch": ("POST", "/", _json(ZEROS), JSON_TYPE, 422, "(B, 4)"),
    "ragged rows": ("POST", "/", _json([ZEROS, ZEROS[:3]]), JSON_TYPE, 422, "observations[1] holds 3 values"),
    "non-numeric": ("POST", "/", _json([ZEROS[:3] + ["x"]]), JSON_TYPE, 422, "observations[0][3]"),
    "null": ("POST", "/", _json([ZEROS[:3] + [None]]), JSON_TYPE, 422, "observations[0][3] is a null"),
    "NaN": ("POST", "/", b'{"observations": [[0,0,NaN,0]]}', JSON_TYPE, 422, "[0][2] is nan"),
    "infinity": ("POST", "/", b'{"observations": [[0,0,0,-Infinity]]}', JSON_TYPE, 422, "-inf"),
    "over float32": ("POST", "/", _json([ZEROS[:3] + [1e300]]), JSON_TYPE, 422, "float32"),
    "empty batch": ("POST", "/", _json([]), JSON_TYPE, 422, "a batch of 0"),
    "a batch over 4096": ("POST", "/", _json([ZEROS] * (MAX_BATCH + 1)), JSON_TYPE, 422, f"{MAX_BATCH + 1}"),
    "malformed msgpack": ("POST", "/", b"\xc1", {"Content-Type": "application/msgpack"}, 400, "malformed msgpack"),
    "msgpack extension": (
        "POST",
        "/",
        msgpack.packb({"observations": msgpack.ExtType(3, b"x")}),
        {"Content-Type": "application/msgpack"},
        400,
        "extension type 3",
    ),
    "msgpack bytes": (
        "POST",
        "/",
        msgpack.packb({"observations": [[b"\x00" * 4]]}, use_bin_type=True),
        {"Content-Type": "application/msgpack"},
        422,
        "byte string",
    ),
    "wrong content type": ("POST", "/", _json([ZEROS]), {"Content-Type": "text/plain"}, 415, "'text/plain'"),
    "form content type": (
        "POST",
        "/",
        b"a=1",
        {"Content-Type": "application/x-www-form-urlencoded"},
        415,
        "x-www-form-urlencoded",
    ),
    "GET /": ("GET", "/", None, {}, 405, "GET /"),
    "PUT /": ("PUT", "/", _json([ZEROS]), JSON_TYPE, 405, "PUT /"),
    "POST /healthz": ("POST", "/healthz", b"{}", JSON_TYPE, 405, "POST /healthz"),
    "no such route": ("POST", "/predict", _json([ZEROS]), JSON_TYPE, 404, "/predict"),
}


@pytest.mark.parametrize("name", list(MALFORMED))
def test_bad_input_is_a_4xx_with_a_one_line_reason(server, name):
    method, path, body, headers, status, detail = MALFORMED[name]
    got, got_headers, answer = server.ask(method, path, body, headers)
    assert got == status, answer
    assert got_headers["content-type"] == "application/json"
    reason = json.loads(answer)["error"]
    assert detail in reason and "\n" not in reason, reason
    if status == 405:
        assert got_headers["allow"] in ("POST", "GET, HEAD")


def test_a_body_over_the_bound_is_413_declared_or_chunked(server):
    limit = server.health()["max_body_bytes"]
    status, _, answer = server.ask("POST", "/", b" " * (limit + 1), JSON_TYPE)
    assert status == 413 and f"{limit + 1:,}" in json.loads(answer)["error"]
    chunks = (b" " * 65536 for _ in range(limit // 65536 + 2))  # no Content-Length: counted as it arrives
    status, _, answer = server.ask("POST", "/", chunks, JSON_TYPE, chunked=True)
    assert status == 413 and f"{limit:,}" in json.loads(answer)["error"]


def test_64_concurrent_keep_alive_clients_get_only_right_answers(server, policy):
    pool = observations(2048, seed=2)
    q = policy.q_values(pool)
    best, tolerance = q.max(axis=1), q_tolerance(q)
    before = server.health()["this_replica"]
    failures: list[str] = []
    answered = [0] * 64
    deadline = time.monotonic() + 5.0

    def client(k: int) -> None:
        rng = np.random.default_rng(100 + k)
        conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=60)
        try:
            while time.monotonic() < deadline and not failures:
                rows = rng.integers(len(pool), size=int(rng.integers(1, 5)))
                conn.request("POST", "/", _json(pool[rows].tolist()), JSON_TYPE)
                response = conn.getresponse()
                body = response.read()
                if response.status != 200:
                    failures.append(f"client {k}: {response.status} {body[:200]!r}")
                    return
                answer = json.loads(body)
                actions = np.asarray(answer["actions"])
                if len(actions) != len(rows) or np.any(q[rows, actions] < best[rows] - tolerance):
                    failures.append(f"client {k}: actions {actions} for rows {rows}")
                if not np.allclose(answer["q_values"], q[rows], rtol=1e-5, atol=tolerance):
                    failures.append(f"client {k}: Q-values {answer['q_values']} for rows {rows}")
                answered[k] += 1
        except Exception as e:  # noqa: BLE001 - any failure of a client fails the test, with its words
            failures.append(f"client {k}: {type(e).__name__}: {e}")
        finally:
            conn.close()

    threads = [threading.Thread(target=client, args=(k,)) for k in range(64)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(90)
    assert not failures, failures[:5]
    assert all(answered), f"some clients got no answer in 5 s: {answered}"
    after = server.health()["this_replica"]
    assert after["requests"] - before["requests"] == sum(answered)
    # Serve's batching gathered concurrent requests into one forward pass
    assert after["passes"] - before["passes"] < sum(answered) and after["largest_pass_requests"] > 1


def test_a_second_server_on_the_same_port_is_refused_in_one_line(server):
    out = subprocess.run(
        serve_command(str(RUN), "--port", str(server.port)), capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 2, out.stderr
    assert out.stderr.strip().count("\n") == 0 and str(server.port) in out.stderr and "in use" in out.stderr
    assert "Traceback" not in out.stderr and out.stdout == ""


def test_a_run_that_is_not_a_run_directory_is_refused_before_ray_starts(tmp_path):
    out = subprocess.run(serve_command(str(tmp_path), "--port", "1"), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and out.stderr.startswith("qfleet serve: ") and out.stderr.count("\n") == 1
    assert str(tmp_path) in out.stderr and "Ray" not in out.stderr


def ray_processes_of(proc: subprocess.Popen) -> tuple[list[psutil.Process], set[str]]:
    """The command's Ray processes (all its descendants), and their session directories."""
    found = psutil.Process(proc.pid).children(recursive=True)
    sessions = {arg.split("=", 1)[1] for p in found for arg in p.cmdline() if arg.startswith("--session-dir=")}
    return found, sessions


def assert_all_gone(found: list[psutil.Process], sessions: set[str]) -> None:
    _, alive = psutil.wait_procs(found, timeout=10)
    assert not [p for p in alive if p.status() != psutil.STATUS_ZOMBIE], alive
    assert sessions and not any(os.path.exists(d) for d in sessions)  # its private Ray directory removed


def test_sigint_while_serve_starts_stops_it_with_130_and_no_ray_process_left():
    proc = subprocess.Popen(
        serve_command(str(RUN), "--port", str(free_port())), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        # Ray is up (its GCS and raylet are the command's) and Serve is starting
        found, sessions = wait_until(lambda: _with_raylet(proc), START_TIMEOUT_S, "the embedded Ray", poll_s=0.1)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(60) == 130
        out, err = proc.communicate()
        assert out == "" and err.splitlines()[-1] == "qfleet serve: stopped by SIGINT while Ray Serve started", err
        assert_all_gone(found, sessions)
    finally:
        if proc.poll() is None:
            proc.kill()


def _with_raylet(proc: subprocess.Popen):
    found, sessions = ray_processes_of(proc)
    return (found, sessions) if "raylet" in {p.name() for p in found} and sessions else None


def test_sigterm_stops_it_with_exit_0_and_no_ray_process_left(server):
    found, sessions = ray_processes_of(server.proc)
    names = " ".join(p.name() for p in found)
    assert "gcs_server" in names and "raylet" in names and "ServeReplica" in names, names
    server.proc.send_signal(signal.SIGTERM)
    assert server.proc.wait(60) == 0, server.proc.stderr.read()
    assert "stopped by SIGTERM" in server.proc.stderr.read() and server.proc.stdout.read() == ""
    assert_all_gone(found, sessions)
