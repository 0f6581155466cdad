"""Several collectors in one actor process (deploy/job/ray/collector_host.py):
which collectors share a host, what the host asks Ray for, and that the
driver's handle on a hosted collector calls the host with its slot."""

import pytest

from deploy.job.ray.collector_host import CollectorHost, HostedCollector, host_demand, host_groups, process_of
from deploy.job.ray.placement import Demand


def test_hosts_take_the_collectors_in_order_the_last_one_fewer():
    assert host_groups(16, 8) == [range(0, 8), range(8, 16)]
    assert host_groups(5, 2) == [range(0, 2), range(2, 4), range(4, 5)]
    assert host_groups(3, 8) == [range(0, 3)]
    assert [list(g) for g in host_groups(4, 1)] == [[0], [1], [2], [3]]


def test_a_hosts_demand_sums_its_collectors_and_pins_them_where_the_first_is_planned():
    demands = [
        Demand("collector", 0.25, 0.0, {"sim": 1.0}, "SPREAD", node_id="a", soft=True),
        Demand("collector", 0.25, 0.5, {"sim": 2.0, "x": 1.0}, "SPREAD", node_id="b"),
        Demand("collector", 0.5),
    ]
    host = host_demand(demands)
    assert (host.num_cpus, host.num_gpus, host.resources) == (1.0, 0.5, {"sim": 3.0, "x": 1.0})
    assert (host.node_id, host.soft, host.strategy) == ("a", True, "SPREAD")
    # Each collector's plan now says the host's node, so the shards it calls home are the host's.
    assert [(d.node_id, d.soft) for d in demands] == [("a", True)] * 3


class Method:
    def __init__(self, name: str, calls: list):
        self.name, self.calls = name, calls

    def remote(self, *args):
        self.calls.append((self.name, args))
        return f"ref of {self.name}"


class FakeHost:
    """What a Ray handle on a CollectorHost looks like to the driver: methods with .remote()."""

    def __init__(self):
        self.calls: list = []
        for name in ("run", "set_weights", "rewind_weights", "stats", "progress", "stop", "eval_results", "where"):
            setattr(self, name, Method(name, self.calls))


def test_a_hosted_collector_calls_its_host_with_its_slot_last_and_is_killed_as_the_host():
    host = FakeHost()
    c = HostedCollector(host, slot=3)
    assert c.run.remote("sink", {"env_steps": 5}) == "ref of run"
    c.set_weights.remote("weights-ref")
    c.rewind_weights.remote()
    c.stats.remote()
    c.progress.remote()
    c.stop.remote()
    c.where.remote()
    assert host.calls == [
        ("run", ("sink", {"env_steps": 5}, 3)),
        ("set_weights", ("weights-ref", 3)),
        ("rewind_weights", (3,)),
        ("stats", (3,)),
        ("progress", (3,)),
        ("stop", (3,)),
        ("where", ()),  # the host's: one node for all its collectors
    ]
    assert process_of(c) is host and process_of(host) is host


class FakeCollector:
    def __init__(self, index: int):
        self.index, self.weights, self.stopped, self.rewound = index, [], False, False

    def set_weights(self, payload):
        self.weights.append(payload)

    def rewind_weights(self):
        self.rewound = True

    def stop(self):
        self.stopped = True

    def stats(self):
        return {"index": self.index}


def test_a_host_gives_published_weights_to_all_its_collectors_and_a_restarted_ones_to_one(monkeypatch):
    monkeypatch.setattr("deploy.job.ray.collector_host.Collector", FakeCollector)
    host = CollectorHost([{"index": 8}, {"index": 9}, {"index": 10}])
    host.set_weights(b"v1")  # the publisher's call: no slot
    host.set_weights(b"v0", 1)  # the driver's to a restarted collector
    assert [c.weights for c in host._collectors] == [[b"v1"], [b"v1", b"v0"], [b"v1"]]
    host.rewind_weights()
    host.stop(2)
    assert [c.rewound for c in host._collectors] == [True] * 3
    assert [c.stopped for c in host._collectors] == [False, False, True]
    assert [host.stats(s)["index"] for s in range(3)] == [8, 9, 10]
    with pytest.raises(AssertionError, match="collector 0's host"):
        host.eval_results()
