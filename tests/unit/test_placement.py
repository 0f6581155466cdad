"""The placement plan (deploy/job/ray/placement.py) over the nodes a cluster reports:
the 2-core default keeps its shares, a cluster spreads, and what no node can
hold is refused with one line naming the key."""

import pytest
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from common.config import ConfigError, load
from deploy.job.errors import ResourceError
from deploy.job.ray.locations import located
from deploy.job.ray.placement import Node, PlacementError, plan_placement

# Ray node ids are 28 bytes of hex; these spell their role at the end.
W1, W2, GPU_NODE = "a1" * 27 + "01", "a1" * 27 + "02", "a1" * 27 + "0f"
LAPTOP = [Node("n0", "127.0.0.1", {"CPU": 2.0, "memory": 1e10, "node:127.0.0.1": 1.0})]
CLUSTER = [
    Node("head", "10.0.0.1", {"CPU": 0.0, "head_node": 1.0}),
    Node(W1, "10.0.0.2", {"CPU": 4.0, "collector_node": 4.0}),
    Node(W2, "10.0.0.3", {"CPU": 4.0, "collector_node": 4.0}),
    Node(GPU_NODE, "10.0.0.4", {"CPU": 2.0, "GPU": 1.0}),
]


def plan(overrides, nodes=CLUSTER, learner_in_driver=False, driver_node=None):
    return plan_placement(load(None, overrides), nodes, learner_in_driver, driver_node)


def test_one_node_packs_as_before_collectors_and_shards_share_one_cpu():
    p = plan(["actors.num_collectors=3", "replay.num_shards=2"], LAPTOP, learner_in_driver=True)
    assert p.mode == "pack" and "1 node" in p.reason
    assert [d.num_cpus for d in p.collectors + p.shards] == [pytest.approx(0.2)] * 5
    assert p.learner is None  # in the driver: its CPU is the driver's
    for d in p.collectors + p.shards:  # one node: nothing pinned, exactly today's options
        assert d.ray_options() == {"num_cpus": pytest.approx(0.2), "num_gpus": 0.0}


def test_several_nodes_spread_collectors_and_put_one_shard_on_each_collector_node():
    p = plan(["actors.num_collectors=6", "replay.num_shards=2"])
    assert p.mode == "spread" and "3 nodes" in p.reason  # the head has no CPUs: not counted
    # PER_NODE: nodes that hold a collector and a shard, in IP order; not the head (no CPU), gpu (2 CPUs) fits too
    assert [d.node_id for d in p.shards] == [W1, W2]
    opts = p.shards[0].ray_options()["scheduling_strategy"]
    # Soft: a shard whose node is lost restarts on another (and reloads its snapshot from run storage)
    assert isinstance(opts, NodeAffinitySchedulingStrategy) and opts.node_id == W1 and opts.soft is True
    # SPREAD collectors next to the shards, round-robin; soft, so one whose node is gone restarts elsewhere
    assert [d.node_id for d in p.collectors] == [W1, W2] * 3 and all(d.num_cpus == 1.0 for d in p.collectors)
    assert p.collectors[0].ray_options()["scheduling_strategy"].soft is True


def test_each_collector_inserts_first_into_the_shards_on_its_node():
    p = plan(["actors.num_collectors=4", "replay.num_shards=4", "placement.shard_resources={collector_node = 1}"])
    # shards W1, W2, W1, W2; collectors W1, W2, W1, W2 (next to shards 0 and 1)
    assert [p.home_shards(i) for i in range(4)] == [[0, 2], [1, 3], [0, 2], [1, 3]]
    # One collector, beside shard 0: shard 1's node has none, so shard 1 is its home too.
    assert plan(["actors.num_collectors=1", "replay.num_shards=2"]).home_shards(0) == [0, 1]
    # Not pinned (SPREAD shards, or one node): every shard is home.
    assert plan(["actors.num_collectors=3", "placement.shard_strategy=SPREAD"]).home_shards(0) is None
    assert plan(["actors.num_collectors=3"], LAPTOP, learner_in_driver=True).home_shards(2) is None


def test_spread_collectors_without_per_node_shards_are_left_to_rays_spread():
    p = plan(["actors.num_collectors=3", "placement.shard_strategy=SPREAD"])
    assert all(d.ray_options()["scheduling_strategy"] == "SPREAD" for d in p.collectors + p.shards)
    assert p.learner.ray_options() == {"num_cpus": 1.0, "num_gpus": 0.0}


def test_more_shards_than_nodes_go_round_robin():
    p = plan(["replay.num_shards=4", "placement.shard_resources={collector_node = 1}"])
    assert [d.node_id for d in p.shards] == [W1, W2, W1, W2]


def test_pack_strategy_pins_a_role_to_one_node_that_holds_all_of_it():
    p = plan(["actors.num_collectors=3", "placement.collector_strategy=PACK"])
    assert {d.node_id for d in p.collectors} == {W1}
    with pytest.raises(PlacementError, match="collector_strategy = 'PACK': no one node holds 5 actors needing CPU 5"):
        plan(["actors.num_collectors=5", "placement.collector_strategy=PACK"])


def test_forced_pack_on_a_cluster_puts_everything_on_the_drivers_node_if_it_fits():
    p = plan(["actors.num_collectors=2", "placement.mode=pack"], driver_node=W2)
    assert {d.node_id for d in p.collectors + p.shards + [p.learner]} == {W2}
    assert sum(d.num_cpus for d in p.collectors + p.shards) == pytest.approx(1.0)


def test_the_evaluator_is_added_to_collector_0():
    p = plan(
        [
            "actors.num_collectors=2",
            "placement.evaluator_num_cpus=0.5",
            "placement.evaluator_resources={collector_node = 1}",
        ]
    )
    assert (p.collectors[0].num_cpus, p.collectors[0].resources) == (1.5, {"collector_node": 1})
    assert (p.collectors[1].num_cpus, p.collectors[1].resources) == (1.0, {})


def test_a_cuda_learner_reserves_a_gpu_and_lands_where_one_is():
    p = plan(["learner.device=cuda"])
    assert p.learner.ray_options()["num_gpus"] == 1.0
    p = plan(["learner.num_gpus=0.5", "learner.device=auto"])
    assert p.learner.num_gpus == 0.5


def test_what_no_node_has_is_refused_in_one_line():
    cpu_only = CLUSTER[:3]
    with pytest.raises(
        PlacementError, match=r"learner.device = 'cuda', learner.num_gpus = 0: the learner needs a GPU but no node"
    ):
        plan(["learner.device=cuda"], cpu_only)
    with pytest.raises(
        PlacementError, match=r"placement.shard_resources: no node of this Ray cluster has 'ssd'.*collector_node"
    ):
        plan(["placement.shard_resources={ssd = 1}"])
    with pytest.raises(PlacementError, match="a collector asks for CPU 8, more than any one node"):
        plan(["placement.collector_num_cpus=8"])
    assert issubclass(PlacementError, ResourceError)  # the CLI's exit 2 and one line


def test_more_than_the_cluster_holds_is_refused_naming_the_actor_that_does_not_fit():
    # 8 collectors x 1 CPU + 2 shards x 1 + learner 1 = 11 CPUs; the nodes have 10.
    with pytest.raises(
        PlacementError, match=r"cannot hold the job \(8 collectors x CPU 1; 2 shards x CPU 1; 1 learner x CPU 1\)"
    ):
        plan(["actors.num_collectors=8", "replay.num_shards=2"])
    plan(["actors.num_collectors=7", "replay.num_shards=2"])  # 10: fits


def test_autoscaling_leaves_missing_resources_to_the_autoscaler():
    p = plan(
        ["learner.device=cuda", "placement.autoscaling=true", "placement.collector_resources={big = 1}"], CLUSTER[:3]
    )
    assert p.learner.num_gpus == 1.0 and p.collectors[0].resources == {"big": 1}


@pytest.mark.parametrize(
    "override, message",
    [
        (
            "placement.collector_strategy=spread",
            "placement.collector_strategy: must be one of 'DEFAULT', 'SPREAD', 'PACK'",
        ),
        ("placement.learner_strategy=PER_NODE", "placement.learner_strategy: must be one of"),
        ("placement.mode=cluster", "placement.mode: must be one of 'auto', 'pack', 'spread'"),
        ("placement.shard_resources={CPU = 1}", "'CPU' is not a custom resource"),
        ("placement.collector_resources={x = 0}", "resource 'x': the amount must be a number > 0"),
        ('placement.collector_resources={x = "a"}', "resource 'x': the amount must be a number > 0"),
    ],
)
def test_bad_placement_config_is_one_line(override, message):
    with pytest.raises(ConfigError, match=message):
        load(None, [override])


def test_located_classes_keep_their_name_for_process_titles():
    from actors.collector import Collector

    placed = located(Collector)
    assert placed.__name__ == "Collector" and issubclass(placed, Collector) and hasattr(placed, "where")
