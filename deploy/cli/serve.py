"""`qfleet serve`: a run's best policy answering HTTP on Ray Serve until a signal (deploy/job/ray/serve.py serves it). More: docs/modules.md."""

from __future__ import annotations

import argparse
import ipaddress
import json
import math
import sys
from functools import partial

from common.errors import RefusedInput
from deploy.cli.saved_policy import BEST_POLICY, add_policy_arguments
from deploy.cli.spine import FAILED, INTERRUPTED, OK, declare, fail
from deploy.tools.policy import MAX_BATCH, Policy, load_policy

HELP = "serve a run's best policy over HTTP (Ray Serve): POST observations, get actions"
DESCRIPTION = (
    f"Serve {BEST_POLICY} over HTTP on Ray Serve, on an embedded Ray of its own, "
    'until Ctrl-C or SIGTERM. POST / with {"observations": [[...], ...]} (JSON, or msgpack with '
    'Content-Type: application/msgpack) answers {"actions": [...], "q_values": [[...]], '
    '"policy_version": N}; GET /healthz says what is served. Concurrent requests are gathered '
    "into one forward pass."
)

EPILOG = """\
examples:
  # http://127.0.0.1:8000/, one replica
  qfleet serve runs/CartPole-v1-20250101-120000
  qfleet serve runs/four --port 8080 --replicas 2
  # every interface: anyone who reaches the port may query it
  qfleet serve runs/four --host 0.0.0.0

  curl -s http://127.0.0.1:8000/ -H 'Content-Type: application/json' \\
      -d '{"observations": [[0.01, -0.02, 0.03, 0.04]]}'
  curl -s http://127.0.0.1:8000/healthz

bad input is a 4xx with {"error": "..."}: 400 a malformed body, 413 one
too large, 415 another content type, 422 observations the policy cannot take.
Needs the extra `serve`: pip install 'qfleet[serve]'
"""

MAX_REPLICAS = 64


def add_serve_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `serve` on the CLI's subparsers; its func is `serve_main`."""
    p = declare(subparsers, "serve", serve_main, HELP, DESCRIPTION, EPILOG)
    p.add_argument("--port", type=int, default=8000, help="the port to listen on (default 8000)")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="the address to listen on (default 127.0.0.1, this machine only; 0.0.0.0: every interface)",
    )
    p.add_argument("--replicas", type=int, default=1, help="copies of the policy answering requests (default 1)")
    return add_policy_arguments(p, "serve the latest checkpoint's network, not the best policy")


def example_request(policy) -> str:
    """How to ask the served policy for one action with curl (zeros as the observation), after its URL."""
    json_type = "-H 'Content-Type: application/json'"
    if policy.obs.one_hot:
        rows = "[0]"
    elif math.prod(policy.obs.obs_shape) <= 16:
        rows = json.dumps([[0.0] * math.prod(policy.obs.obs_shape)])
    else:
        shape = "x".join(map(str, policy.obs.obs_shape))
        return f'{json_type} -d @obs.json (obs.json: {{"observations": [...]}}, each observation {shape})'
    return f"{json_type} -d '{{\"observations\": {rows}}}'"


def _loopback(host: str) -> bool:
    try:
        return host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:  # a name: whatever it resolves to is not known to be this machine only
        return False


def serve_main(args: argparse.Namespace) -> int:
    from deploy.job.process.signals import graceful_stop

    # Installed first: a Ctrl-C while the policy loads or Ray starts is a clean stop, not a traceback.
    with graceful_stop() as stop:
        return _serve(args, stop)


def _serve(args: argparse.Namespace, stop) -> int:
    if not 1 <= args.replicas <= MAX_REPLICAS:
        return fail(f"--replicas {args.replicas}: expected 1 to {MAX_REPLICAS}", "serve")
    try:
        saved = load_policy(args.run, latest=args.latest)  # not a run: refused here, before Ray starts
    except RefusedInput as e:
        return fail(str(e), "serve")
    try:
        from deploy.job.ray.serve import check_port
    except ImportError as e:  # Ray Serve's own packages (starlette, uvicorn, fastapi...) are the extra's
        return fail(f"needs the extra `serve`: pip install 'qfleet[serve]' ({e})", "serve")
    try:
        check_port(args.host, args.port)
    except RefusedInput as e:
        return fail(str(e), "serve")

    from deploy.job.errors import JobError
    from deploy.job.process.signals import Stopped
    from deploy.job.ray.serve import serve_policy

    env = saved.config.env.id
    curl = example_request(Policy(saved))

    def ready(url: str) -> None:
        copies = f"{args.replicas} replica{'s' if args.replicas > 1 else ''}"
        print(
            f"{env}: {saved.what}, policy_version {saved.updates}, at {url} ({copies}); try: curl -s {url} {curl}",
            flush=True,
        )

    if stop.is_set():
        return fail(f"stopped by {stop.signal_name} before Ray started", "serve", INTERRUPTED)
    print(
        f"{env}: starting an embedded Ray and Ray Serve on {args.host} (a few seconds) ...", file=sys.stderr, flush=True
    )
    if not _loopback(args.host):
        print(
            f"{env}: --host {args.host}: other machines can reach it, and it asks no one who they are", file=sys.stderr
        )
    try:
        # each replica makes its own Policy of the saved weights
        serve_policy(partial(Policy, saved), MAX_BATCH, args.host, args.port, args.replicas, stop, ready)
    except Stopped as e:
        return fail(str(e), "serve", INTERRUPTED)
    except RefusedInput as e:  # the port taken while Ray started
        return fail(str(e), "serve")
    except JobError as e:
        return fail(str(e), "serve", FAILED)
    print(f"{env}: stopped by {stop.signal_name or 'a signal'}; Ray Serve and Ray shut down", file=sys.stderr)
    return OK
