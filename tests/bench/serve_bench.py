"""Serving: `qfleet serve` on a trained CartPole run under load, beside the same policy run in process with onnxruntime.

    python tests/bench/serve_bench.py [--run RUN_DIR] [--seconds 30]

The run: --run, else one trained here with `qfleet train` (the default
config, CartPole-v1, to its solve). `qfleet serve RUN --port P` as its own
process (one replica, the embedded Ray), then closed-loop clients in this
process, each a thread with its own keep-alive http.client connection,
sending the next request as soon as its answer is read: 1, 8 and 64 clients
of single-observation JSON requests, then 64 clients of 32-observation
batches, each for --seconds. Every answer is checked (status 200, the
actions of the observations sent: one per observation, in range). Latency
is the client's, from the request's send to its answer's last byte.
Observations are CartPole states from the env, 4,096 of them gathered
first and sent in turn.

Then, with the server stopped, the same policy exported (`qfleet export RUN
--format onnx`) and run in this process: an onnxruntime InferenceSession
(one intra-op thread) called in a loop on single observations by 1 and by
8 threads, and by 1 thread on batches of 32, each for --seconds.

Writes docs/bench-results/serve.json (machine, the load averages before and
after, every row) and prints the table docs/benchmarks.md's "Serving" shows.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from common_bench import save
from report import serving_section

ROWS = [(1, 1), (8, 1), (64, 1), (64, 32)]  # (clients, observations per request)
ORT_ROWS = [(1, 1), (8, 1), (1, 32)]  # (threads, observations per call)
START_TIMEOUT_S = 180


def qfleet(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], check=True, **kwargs)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def observations(n: int = 4096) -> np.ndarray:
    """CartPole states the env visits under random actions."""
    import gymnasium as gym

    env = gym.make("CartPole-v1")
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    out = []
    while len(out) < n:
        out.append(obs)
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(2)))
        if terminated or truncated:
            obs, _ = env.reset()
    return np.asarray(out, dtype=np.float32)


def wait_ready(port: int, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"qfleet serve exited {proc.returncode} before it answered")
        try:
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=2)
            conn.request("GET", "/healthz")
            if conn.getresponse().status == 200:
                return
        except OSError:
            pass
        time.sleep(0.25)
    raise RuntimeError(f"qfleet serve did not answer within {START_TIMEOUT_S}s")


def stats(latencies: list[float], calls: int, seconds: float, per_call: int, errors: int = 0) -> dict:
    ms = np.asarray(latencies) * 1e3
    return {
        "calls": calls,
        "seconds": round(seconds, 2),
        "calls_per_s": round(calls / seconds, 1),
        "observations_per_s": round(calls * per_call / seconds, 1),
        "p50_ms": round(float(np.percentile(ms, 50)), 3),
        "p99_ms": round(float(np.percentile(ms, 99)), 3),
        "errors": errors,
    }


def load(port: int, clients: int, per_request: int, seconds: float, obs: np.ndarray) -> dict:
    """`clients` closed-loop keep-alive clients for `seconds`: requests/s, latency p50/p99, errors."""
    bodies = [
        json.dumps({"observations": obs[i : i + per_request].tolist()}).encode()
        for i in range(0, len(obs) - per_request + 1, per_request)
    ]

    def client(_k: int) -> Call:
        conn = [http.client.HTTPConnection("127.0.0.1", port, timeout=30)]
        headers = {"Content-Type": "application/json"}

        def call(body: bytes) -> tuple[float | None, bool]:
            try:
                conn[0].request("POST", "/", body, headers)
                response = conn[0].getresponse()
                answer = response.read()
                done = time.perf_counter()
                actions = json.loads(answer)["actions"] if response.status == 200 else None
            except (OSError, http.client.HTTPException, ValueError, KeyError):
                conn[0].close()
                conn[0] = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
                return None, False
            return done, actions is not None and len(actions) == per_request and all(a in (0, 1) for a in actions)

        return call

    latencies, elapsed, errors = closed_loop(client, clients, seconds, bodies)
    return stats(latencies, len(latencies), elapsed, per_request, errors)


def ort_loop(model: Path, threads: int, per_call: int, seconds: float, obs: np.ndarray) -> dict:
    """An onnxruntime session (one intra-op thread) called in a loop by `threads` threads."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(model), options, providers=["CPUExecutionProvider"])
    batches = [obs[i : i + per_call] for i in range(0, len(obs) - per_call + 1, per_call)]

    def worker(_k: int) -> Call:
        def call(x: np.ndarray) -> tuple[float | None, bool]:
            session.run(["q"], {"obs": x})[0].argmax(axis=1)
            return time.perf_counter(), True

        return call

    latencies, elapsed, _ = closed_loop(worker, threads, seconds, batches)
    return stats(latencies, len(latencies), elapsed, per_call)


# One thread's call on one item: (when its answer was complete, whether it was right); (None, False) for a
# call that failed (counted as an error, not timed).
Call = Callable[[Any], tuple[float | None, bool]]


def closed_loop(
    make_call: Callable[[int], Call], n: int, seconds: float, items: list
) -> tuple[list[float], float, int]:
    """n threads released together, thread k calling its own make_call(k) on items k, k + n, k + 2n, ...
    (round the list) until `seconds` have passed, each call as soon as the last answered. Returns every
    timed call's latency, the seconds the threads ran, and the calls that failed or answered wrong."""
    latencies: list[list[float]] = [[] for _ in range(n)]
    errors = [0] * n
    start = threading.Barrier(n + 1)
    stop_at = [0.0]

    def work(k: int) -> None:
        call, i = make_call(k), k
        start.wait()
        while time.perf_counter() < stop_at[0]:
            item = items[i % len(items)]
            i += n
            began = time.perf_counter()
            done, right = call(item)
            errors[k] += not right
            if done is not None:
                latencies[k].append(done - began)

    threads = [threading.Thread(target=work, args=(k,), daemon=True) for k in range(n)]
    for t in threads:
        t.start()
    stop_at[0] = time.perf_counter() + seconds
    began = time.perf_counter()
    start.wait()
    for t in threads:
        t.join()
    return [x for per in latencies for x in per], time.perf_counter() - began, sum(errors)


def get_json(port: int, path: str) -> dict:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", path)
    return json.loads(conn.getresponse().read())


def serve_rows_of(run: Path, seconds: float, obs: np.ndarray) -> tuple[dict, list[dict], int, int]:
    """`qfleet serve RUN` as its own process under each of ROWS' loads in turn: (its /healthz, the rows,
    the passes its replica made, its exit status once SIGTERMed)."""
    port = free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "serve", str(run), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    rows = []
    try:
        wait_ready(port, server)
        health = get_json(port, "/healthz")
        load(port, 8, 1, 2.0, obs)  # warm-up: connections, the replica's first passes
        for clients, per_request in ROWS:
            row = {"clients": clients, "per_call": per_request, **load(port, clients, per_request, seconds, obs)}
            print(row, flush=True)
            rows.append(row)
        passes = get_json(port, "/healthz")["this_replica"]
    finally:
        server.send_signal(signal.SIGTERM)
        server_rc = server.wait(120)
    return health, rows, passes, server_rc


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--run", type=Path, help="a trained CartPole run (default: train one here)")
    parser.add_argument("--seconds", type=float, default=30.0, help="length of each row (default 30)")
    args = parser.parse_args()
    load_before = os.getloadavg()
    obs = observations()
    with tempfile.TemporaryDirectory() as tmp:
        run = args.run
        if run is None:
            run = Path(tmp) / "run"
            print("training a CartPole run ...", flush=True)
            qfleet("train", "--out", str(run), stdout=subprocess.DEVNULL)
        model = Path(tmp) / "policy.onnx"
        qfleet("export", str(run), "--format", "onnx", "--out", str(model), stdout=subprocess.DEVNULL)
        health, serve_rows, passes, server_rc = serve_rows_of(run, args.seconds, obs)
        ort_rows = []
        for threads, per_call in ORT_ROWS:
            row = {"threads": threads, "per_call": per_call, **ort_loop(model, threads, per_call, args.seconds, obs)}
            print(row, flush=True)
            ort_rows.append(row)
    result = {
        "command": "python tests/bench/serve_bench.py" + (f" --seconds {args.seconds:g}" if args.seconds != 30 else ""),
        "env": health.get("env"),
        "policy": health.get("policy"),
        "policy_version": health.get("policy_version"),
        "seconds_per_row": args.seconds,
        "load_average_before": [round(v, 2) for v in load_before],
        "load_average_after": [round(v, 2) for v in os.getloadavg()],
        "server_exit_status": server_rc,
        "replica_passes": passes,
        "serve": serve_rows,
        "onnxruntime": ort_rows,
    }
    path = save("serve", result)
    print("\n".join(serving_section(json.loads(path.read_text()))))  # as saved: the machine's line added
    print(f"-> {path}")


if __name__ == "__main__":
    main()
