"""The job on a real multi-node Ray cluster (ray.cluster_utils.Cluster: three
raylets on this machine, each its own CPUs and a custom resource): where the
placement config put each actor is where summary.json says it ran, and the
job still learns.

Its own Ray (not the session's embedded one): the test module starts and
stops the cluster around its tests.
"""

import atexit
import json
import os
import signal
import threading
import time
from collections import Counter

import pytest
import ray
from ray.cluster_utils import Cluster

from common.config import load
from deploy.job.errors import ResourceError
from deploy.job.ray.launch import run_ray
from deploy.job.ray.ray_session import ray_session

# A head with 1 CPU (the driver's node) and two worker nodes with 2 CPUs each.
NODES = [
    {"num_cpus": 1, "resources": {"head_node": 1}},
    {"num_cpus": 2, "resources": {"collector_node": 8, "worker_a": 1}},
    {"num_cpus": 2, "resources": {"collector_node": 8, "worker_b": 1}},
]


RESTORED: list = []  # the session's Ray, started again after this module


@pytest.fixture(scope="module")
def cluster():
    session_ray = ray.is_initialized()  # the session's embedded Ray (conftest's ray_local), if a test started it
    if session_ray:
        ray.shutdown()
    c = Cluster(initialize_head=True, head_node_args=NODES[0])
    try:
        for args in NODES[1:]:
            c.add_node(**args)
        c.wait_for_nodes()
        ray.init(address=c.address, logging_level="WARNING")
        yield c
    finally:
        ray.shutdown()
        c.shutdown()
        if session_ray:  # back as conftest made it, for the modules after this one (its fixture shuts it down)
            restored = ray_session(None)
            restored.__enter__()
            RESTORED.append(restored)  # held (a dropped one would shut Ray down now), left at exit
            atexit.register(restored.__exit__, None, None, None)


def node_of(c: Cluster, resource: str) -> str:
    return next(n["NodeID"] for n in ray.nodes() if n["Alive"] and n["Resources"].get(resource))


def test_collectors_spread_and_one_shard_per_collector_node(cluster, tmp_path):
    # 4 collectors spread over the nodes that have `collector_node`, 2 shards
    # one per such node (PER_NODE), the learner an actor pinned to the head.
    config = load(
        "deploy/configs/gridworld.toml",
        [
            "actors.num_collectors=4",
            "replay.num_shards=2",
            "actors.envs_per_collector=4",
            "placement.collector_num_cpus=0.5",
            "placement.shard_num_cpus=0.25",
            "placement.collector_resources={collector_node = 1}",
            "placement.learner_resources={head_node = 1}",
            # Learned enough to tell: Q within 0.2 of Q* and the greedy policy optimal everywhere.
            "run.target_q_error=0.2",
            "run.max_wall_s=60",
            "run.seed=1",
        ],
    )
    summary = run_ray(config, tmp_path, time.time(), learner_in_driver=False)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["placement"]["mode"] == "spread" and "3 nodes" in on_disk["placement"]["reason"]

    workers = {node_of(cluster, "worker_a"), node_of(cluster, "worker_b")}
    head = node_of(cluster, "head_node")
    collector_nodes = [c["node_id"] for c in on_disk["collectors"]]
    assert None not in collector_nodes, on_disk["collectors"]
    assert set(collector_nodes) <= workers  # only nodes with collector_node
    assert len(set(collector_nodes)) == 2, Counter(collector_nodes)  # SPREAD: both of them
    shard_nodes = [s["node_id"] for s in on_disk["shards"]]
    assert sorted(shard_nodes) == sorted(workers)  # PER_NODE: one on each collector node
    assert on_disk["learner"] == {
        "host": "actor",
        "node_id": head,
        "node_ip": on_disk["learner"]["node_ip"],
        "restarts": 0,
        "updates_lost": [],
    }
    assert all(c["node_ip"] for c in on_disk["collectors"] + on_disk["shards"])

    assert summary["solved"], f"q_error {summary.get('q_error')}"
    assert summary["policy_matches_optimal"] is True
    for c in on_disk["collectors"]:
        assert c["weight_updates"] >= 2, c  # weights reached every node
        # Ape-X: each collector's data goes to the shard on its own node.
        home = [j for j, node in enumerate(shard_nodes) if node == c["node_id"]]
        assert c["home_shards"] == home, (c, shard_nodes)
        stored = c["stored_per_shard"] or [0] * len(shard_nodes)  # none yet: the rate limiter held it back
        assert sum(stored[j] for j in home) >= 0.9 * sum(stored), (c, shard_nodes)
    nodes_that_stored = {c["node_id"] for c in on_disk["collectors"] if sum(c["stored_per_shard"] or [0])}
    assert nodes_that_stored == workers, on_disk["collectors"]


def kill_the_learner_after_a_checkpoint(run_dir, killed: list, updates_since: float = 1.5) -> None:
    """Once a checkpoint with updates is on disk, and the learner has gone on
    for `updates_since` seconds past it, SIGKILL the learner actor's process."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        files = [f for f in (run_dir / "checkpoint").glob("learner-*.msgpack") if f.name != "learner-0.msgpack"]
        if files:
            break
        time.sleep(0.1)
    else:
        return
    time.sleep(updates_since)
    where = ray.get(ray.get_actor("qfleet-learner").where.remote())
    os.kill(where["pid"], signal.SIGKILL)
    killed.append(where["pid"])


def test_a_learner_killed_mid_run_is_restarted_from_its_checkpoint_and_the_job_solves(cluster, tmp_path):
    # The learner an actor on one worker node, the collector (and its shard)
    # on the other; checkpoints every 2 s; the learner's process SIGKILLed
    # 1.5 s after the first checkpoint with updates.
    config = load(
        None,
        [
            "placement.learner_resources={worker_a = 1}",
            "placement.collector_resources={worker_b = 1}",
            "run.checkpoint_period_s=2",
            "run.max_wall_s=180",
            "run.seed=0",
        ],
    )
    killed: list = []
    killer = threading.Thread(target=kill_the_learner_after_a_checkpoint, args=(tmp_path, killed), daemon=True)
    killer.start()
    summary = run_ray(config, tmp_path, time.time(), learner_in_driver=False)
    killer.join(5)
    assert killed, "the learner was never killed"
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert summary["solved"] and on_disk["solved"], on_disk.get("status")
    learner = on_disk["learner"]
    assert learner["restarts"] == 1, learner
    # It had been updating for 1.5 s past the checkpoint it came back from.
    assert len(learner["updates_lost"]) == 1 and learner["updates_lost"][0] > 0, learner
    # The collectors took the restored learner's weights (lower versions than they held).
    assert all(c["policy_version"] > 0 for c in on_disk["collectors"]), on_disk["collectors"]
    assert on_disk["confirmations"][-1]["solved"] is True


def test_a_resource_no_node_has_is_refused_before_anything_starts(cluster, tmp_path):
    config = load(None, ["placement.collector_resources={gpu_box = 1}"])
    started = time.monotonic()
    with pytest.raises(ResourceError, match="placement.collector_resources: no node of this Ray cluster has 'gpu_box'"):
        run_ray(config, tmp_path, time.time(), learner_in_driver=False)
    assert time.monotonic() - started < 10  # refused, not left waiting for a node
    assert not [a for a in ray.util.list_named_actors(all_namespaces=True) if a["name"].startswith("qfleet-")]
    assert json.loads((tmp_path / "summary.json").read_text())["status"] == "failed"
