"""A whole worker node lost mid-run (ray.cluster_utils.Cluster.remove_node:
its raylet and every worker on it killed), with run storage on an
S3-compatible server: the node's shard comes back on the node left with its
snapshot's items, its collector runs there too, and the job goes on."""

import json
import threading
import time

import pytest
import ray
from ray.cluster_utils import Cluster

from common import storage
from common.config import load
from deploy.job.ray.launch import run_ray
from deploy.job.ray.ray_session import ray_session
from deploy.rundir.layout import snapshot_name
from deploy.rundir.run_dir import RunDir

HEAD = {
    "num_cpus": 1,
    "resources": {"head_node": 1},
    # Node deaths noticed in about 2 s rather than Ray's default 30 s or so.
    "_system_config": {"health_check_period_ms": 500, "health_check_failure_threshold": 4},
}
WORKER = {"num_cpus": 2, "resources": {"collector_node": 8}}


@pytest.fixture
def cluster(bucket):  # after the S3 server: Ray's processes inherit its endpoint and credentials
    session_ray = ray.is_initialized()
    if session_ray:
        ray.shutdown()
    c = Cluster(initialize_head=True, head_node_args=HEAD)
    try:
        workers = [c.add_node(**WORKER) for _ in range(2)]
        c.wait_for_nodes()
        ray.init(address=c.address, logging_level="WARNING")
        yield c, workers
    finally:
        ray.shutdown()
        c.shutdown()
        if session_ray:
            restored = ray_session(None)
            restored.__enter__()
            import atexit

            atexit.register(restored.__exit__, None, None, None)


def remove_a_shards_node_once_snapshots_are_stored(c, workers, uri, removed: list) -> None:
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        names = storage.listdir(uri)
        if all(names.get(snapshot_name(j), 0) > 10_000 for j in range(2)):
            break
        time.sleep(0.2)
    else:
        return
    where = ray.get(ray.get_actor("qfleet-shard-1").where.remote())
    node = next(w for w in workers if w.node_id == where["node_id"])
    c.remove_node(node, allow_graceful=False)
    removed.append(where)


def test_a_lost_node_s_shard_and_collector_come_back_on_the_node_left(cluster, bucket, tmp_path):
    c, workers = cluster
    uri = storage.join(bucket, "lost-node")
    config = load(
        None,
        [
            "actors.num_collectors=2",
            "replay.num_shards=2",
            "placement.collector_num_cpus=0.5",
            "placement.shard_num_cpus=0.25",
            "placement.collector_resources={collector_node = 1}",
            "placement.shard_resources={collector_node = 1}",
            "run.snapshot_period_s=1.0",
            "run.stop_on_target=false",
            "run.max_wall_s=45",
            "run.seed=0",
        ],
    )
    removed: list = []
    killer = threading.Thread(
        target=remove_a_shards_node_once_snapshots_are_stored, args=(c, workers, uri, removed), daemon=True
    )
    killer.start()
    summary = run_ray(config, RunDir(tmp_path, uri), time.time())
    killer.join(5)
    assert removed, "the node was never removed"
    lost = removed[0]["node_id"]
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert summary["solved"] and on_disk["solved"], on_disk.get("status")
    assert on_disk["status"] == "finished" and on_disk["stop_reason"] == "max_wall_s"
    shard = on_disk["shards"][1]
    assert shard["restarts"] >= 1 and shard["node_id"] != lost, shard
    assert shard["restored_items"] > 0 and shard["restore_error"] is None, shard  # from its snapshot in the store
    assert all(col["node_id"] != lost for col in on_disk["collectors"]), on_disk["collectors"]
    moved = {m["actor"] for m in on_disk["moved"] if m["from_node_id"] == lost}
    assert "shard 1" in moved and any(a.startswith("collector") for a in moved), on_disk["moved"]
