"""`qfleet serve`'s requests without Ray: PolicyEndpoint routes, reads and checks them, one
forward pass over several requests' batches is each request's own answer, and the policies
that take indices (Discrete) or stored pixel values are asked as they take them. The server
itself, over HTTP: tests/integration/test_serve.py."""

from __future__ import annotations

import argparse
import asyncio
import json

import msgpack
import numpy as np
import pytest
from test_eval_cli import PIXELS, make_run

from deploy.cli.serve import add_serve_parser, example_request
from deploy.job.errors import InputError
from deploy.job.ray.serve import PolicyEndpoint, body_limit, check_port, url_of
from deploy.tools.policy import MAX_BATCH, Policy, load_policy


def endpoint_of(saved) -> PolicyEndpoint:
    return PolicyEndpoint(Policy(saved), MAX_BATCH)


async def _chunks(body: bytes):
    yield body


def ask(endpoint: PolicyEndpoint, body: bytes, content_type: str | None = "application/json", method="POST", path="/"):
    headers = {"content-type": content_type} if content_type else {}
    answer = asyncio.run(endpoint.answer(method, path, headers, _chunks(body)))
    if answer.content_type == "application/msgpack":
        return answer.status, msgpack.unpackb(answer.body)
    return answer.status, json.loads(answer.body)


@pytest.fixture(scope="module")
def cartpole(tmp_path_factory):
    run = tmp_path_factory.mktemp("serve") / "cartpole"
    make_run(run, seed=3)
    return load_policy(run)


def test_one_pass_over_several_requests_answers_each_its_own(cartpole):
    endpoint, policy = endpoint_of(cartpole), Policy(cartpole)
    rng = np.random.default_rng(0)
    batches = [rng.normal(size=(n, 4)).astype(np.float32) for n in (1, 5, 2)]
    answers = endpoint.q_of_batches(batches)
    assert [len(q) for q in answers] == [1, 5, 2]
    for x, q in zip(batches, answers):
        np.testing.assert_allclose(q, policy.q_values(x), rtol=1e-6, atol=1e-7)
    assert (endpoint.counts.passes, endpoint.counts.largest_pass, endpoint.counts.largest_pass_requests) == (1, 8, 3)


@pytest.mark.parametrize("content_type", [None, "application/json; charset=utf-8", "application/msgpack"])
def test_an_answer_is_the_policys_in_the_requests_format(cartpole, content_type):
    endpoint, policy = endpoint_of(cartpole), Policy(cartpole)
    obs = np.random.default_rng(1).normal(size=(3, 4)).round(5).tolist()
    pack = msgpack.packb if content_type == "application/msgpack" else lambda d: json.dumps(d).encode()
    status, answer = ask(endpoint, pack({"observations": obs}), content_type)
    assert status == 200
    assert answer["actions"] == policy.act(np.asarray(obs)).tolist() and answer["policy_version"] == 0
    np.testing.assert_allclose(answer["q_values"], policy.q_values(np.asarray(obs)), rtol=1e-6)
    assert endpoint.counts.requests == 1 and endpoint.counts.observations == 3


def test_health_says_what_is_served(cartpole):
    status, health = ask(endpoint_of(cartpole), b"", None, "GET", "/healthz")
    assert status == 200 and health["env"] == "CartPole-v1" and health["policy"] == "latest checkpoint"
    assert health["observation_shape"] == [4] and health["actions"] == 2 and health["max_batch"] == 4096


def test_the_body_bound_fits_a_full_batch_in_json(cartpole):
    limit = body_limit(Policy(cartpole).obs, MAX_BATCH)
    full = json.dumps({"observations": [[-1.2345678901234567e-05] * 4] * 4096}).encode()
    assert len(full) < limit < 1024**2
    status, answer = ask(endpoint_of(cartpole), b" " * (limit + 1))
    assert status == 413 and f"{limit:,}" in answer["error"]


def test_discrete_observations_are_indices(tmp_path):
    make_run(tmp_path / "lake", ["env.id=FrozenLake-v1"])
    saved = load_policy(tmp_path / "lake")
    endpoint, policy = endpoint_of(saved), Policy(saved)
    status, answer = ask(endpoint, b'{"observations": [0, 5, 15]}')
    assert status == 200 and answer["actions"] == policy.act(np.array([0, 5, 15])).tolist()
    for body, detail in [
        (b'{"observations": [16]}', "Discrete(16)"),
        (b'{"observations": [1.5]}', "whole numbers"),
        (b'{"observations": 3}', "not a list"),
        (b'{"observations": [[3]]}', "(1, 1)"),
    ]:
        status, answer = ask(endpoint, body)
        assert status == 422 and detail in answer["error"], answer
    assert example_request(policy).endswith("""-d '{"observations": [0]}'""")


def test_image_observations_are_their_stored_values(tmp_path):
    make_run(tmp_path / "pixels", PIXELS)
    saved = load_policy(tmp_path / "pixels")
    endpoint, policy = endpoint_of(saved), Policy(saved)
    frames = np.random.default_rng(2).integers(0, 256, size=(2, 1, 9, 12))
    status, answer = ask(endpoint, json.dumps({"observations": frames.tolist()}).encode())
    assert status == 200 and answer["actions"] == policy.act(frames.astype(np.uint8)).tolist()
    for bad in (frames - 1, frames + 0.5):
        status, answer = ask(endpoint, json.dumps({"observations": bad.tolist()}).encode())
        assert status == 422 and "0 to 255" in answer["error"]


def test_a_port_in_use_is_named_and_a_host_that_is_not_here_refused():
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(InputError, match=f"--port {port}: 127.0.0.1:{port} is already in use"):
            check_port("127.0.0.1", port)
    with pytest.raises(InputError, match="--port 0: expected 1 to 65535"):
        check_port("127.0.0.1", 0)
    with pytest.raises(InputError, match="--host 192.0.2.1: not an address of this machine"):
        check_port("192.0.2.1", 8000)
    assert url_of("0.0.0.0", 8000) == "http://127.0.0.1:8000/" and url_of("::1", 80) == "http://[::1]:80/"


@pytest.mark.parametrize("argv", [["--replicas", "0"], ["--replicas", "65"]])
def test_replicas_out_of_range_are_refused_in_one_line(cartpole, capsys, argv):
    parser = argparse.ArgumentParser()
    add_serve_parser(parser.add_subparsers())
    args = parser.parse_args(["serve", str(cartpole.run_dir), *argv])
    assert args.func(args) == 2
    assert capsys.readouterr().err == f"qfleet serve: --replicas {argv[1]}: expected 1 to 64\n"


def test_a_run_in_a_store_is_served_from_a_local_copy_and_a_prefix_without_one_is_refused(bucket, capsys):
    """serve reads an s3:// run as eval does (a local copy kept while it serves); nothing there: one line, exit 2."""
    from deploy.cli.main import main

    assert main(["serve", f"{bucket}/no-run-here"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"qfleet: {bucket}/no-run-here: holds no run"), err
