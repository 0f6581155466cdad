"""A component that stops answering is named, restarted once, and fails the run if it never recovers."""

import pytest

from deploy.job.ray.stalls import STALL_LIMIT, StalledError, StallWatch


def test_a_silent_component_is_named_then_restarted_then_fails_the_run_if_it_never_recovers():
    restarts = []
    watch = StallWatch(stall_s=10.0, restart=restarts.append)
    quiet = {"shard 0": (0.0, "has not answered"), "shard 1": (9.9, "has not answered")}
    assert watch.check(quiet, now=100.0) == [] and restarts == []
    assert watch.check({"shard 1": (10.0, "has not answered")}, now=101.0) == ["shard 1 10s"]
    assert restarts == []  # named, not yet past its limit
    assert watch.check({"shard 1": (STALL_LIMIT * 10.0, "has not answered")}, now=121.0) == ["shard 1 30s"]
    assert restarts == ["shard 1"] and watch.log[-1]["action"] == "restarted"
    # The new process is silent from the start and stays so: the run fails, naming it.
    with pytest.raises(StalledError, match=r"shard 1 has not answered for 31 s, again after a restart"):
        watch.check({"shard 1": (31.0, "has not answered")}, now=152.0)
    assert [e["action"] for e in watch.log] == ["restarted", "failed"]


def test_a_component_that_recovered_from_its_restart_may_be_restarted_again():
    restarts = []
    watch = StallWatch(stall_s=5.0, restart=restarts.append)
    busy = "has been inside its env's step()"
    watch.check({"collector 2": (15.0, busy)}, now=10.0)
    watch.check({"collector 2": (0.0, busy)}, now=20.0)  # answering again, but not yet for a whole limit
    assert "collector 2" in watch.restarted
    watch.check({"collector 2": (0.0, busy)}, now=25.0)  # 15 s of answers since its restart: recovered
    assert "collector 2" not in watch.restarted
    watch.check({"collector 2": (15.0, busy)}, now=500.0)  # a second hang, much later: restarted again
    assert restarts == ["collector 2", "collector 2"]


def test_the_longest_silent_are_named_first():
    watch = StallWatch(stall_s=10.0, restart=lambda name: None)
    silences = {"collector 1": (12.0, "x"), "shard 0": (25.0, "x"), "collector 9": (10.0, "x"), "shard 1": (3.0, "x")}
    assert watch.check(silences, now=1.0) == ["shard 0 25s", "collector 1 12s", "collector 9 10s"]
