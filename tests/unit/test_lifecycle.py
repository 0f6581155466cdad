"""The small reliability contracts, without Ray: each was a hole found by trying to break a run.

- the sharded sink never blocks past its stop: it says "not now" instead,
  and a chunk refused by every shard waits a back-off before it is offered
  again (only that chunk);
- a collector's stop() before run() is not lost, and run(progress) restores
  its counters before the first step;
- an env that raises is rebuilt a bounded number of times, then named;
- a learner starved by the rate limiter republishes its weights; a resumed
  learner's first update uses the schedule's rate at its update count;
- the wall budget counts a resumed run's earlier sessions; a run may train
  on past its target; a failed run's summary says so;
- run directories are claimed once and locked; a failed checkpoint write
  leaves the previous checkpoint and no stray file;
- --local mode checkpoints, and resumes from them.
"""

from __future__ import annotations

import io
import json
import threading
import time

import numpy as np
import pytest
from batches import constant_batch

from actors.collector import Collector, EnvFailure
from common import wire
from common.config import EnvConfig, load
from common.files import write_atomic
from common.nets import NetSpec
from deploy.job.local import LocalJob, run_local
from deploy.job.monitor import Counters, RunMonitor
from deploy.rundir import checkpoint
from deploy.rundir.checkpoint import RunState
from deploy.rundir.layout import LOCK_FILE, RunDirError, claim, holds_a_run, lock, snapshot_name
from learner.learner import Learner
from replay.client import ShardDown, ShardedSink

# -- the sink ---------------------------------------------------------------


class SlowRefusingShards:
    """A transport whose shards refuse the first `refusals` offers, answering
    each call only once `answered` is set (like a shard actor that is busy)."""

    immediate = False

    def __init__(self, num_shards: int, refusals: int = 0):
        self.num_shards = num_shards
        self.refusals = refusals
        self.answered = threading.Event()
        self.offers: list[tuple[int, int]] = []  # (shard, chunk id)

    def prepare(self, batch):
        return int(batch.policy_version[0])  # the chunk's id

    down: frozenset = frozenset()  # shards whose calls fail as a dead actor's do

    def insert(self, shard, prepared, n):
        self.offers.append((shard, prepared))
        if shard in self.down:
            return ShardDown
        accepted = n if self.refusals <= 0 else 0
        self.refusals -= 1
        return accepted

    def wait(self, calls, timeout_s):
        if not self.answered.is_set():
            self.answered.wait(timeout_s)
        return list(calls) if self.answered.is_set() else []

    def result(self, call):
        if call is ShardDown:
            raise ShardDown()
        return call


def chunk(chunk_id: int, n: int = 4):
    """A chunk of zero transitions that says which it is by its policy version."""
    return constant_batch(n, obs_dim=4, policy_version=chunk_id)


def test_a_full_sink_says_not_now_instead_of_blocking():
    shards = SlowRefusingShards(1)
    sink = ShardedSink(shards, max_inflight=2)
    assert sink.insert(chunk(0)) and sink.insert(chunk(1))
    began = time.monotonic()
    assert not sink.insert(chunk(2))  # both calls still unanswered: the caller's loop keeps control
    assert time.monotonic() - began < 0.5
    shards.answered.set()
    assert sink.insert(chunk(2))
    assert sink.flush(1.0) and sink.stored == 12


def test_a_chunk_every_shard_refused_waits_a_back_off_and_only_it_is_resent():
    shards = SlowRefusingShards(2, refusals=2)
    shards.answered.set()
    sink = ShardedSink(shards, max_inflight=1, backoff_s=(0.2, 0.2))
    assert sink.insert(chunk(7))  # refused by shard 0, then by shard 1: parked
    sink._settle(0.0)
    sink._settle(0.0)
    assert shards.offers == [(0, 7), (1, 7)]
    assert not sink.insert(chunk(8))  # the parked chunk holds the one slot
    assert shards.offers == [(0, 7), (1, 7)]  # nothing resent during the back-off
    time.sleep(0.25)
    assert sink.flush(1.0)
    assert shards.offers == [(0, 7), (1, 7), (0, 7)] and sink.refused == 2


def test_a_sink_inserts_into_its_home_shards_and_leaves_them_only_for_a_dead_one():
    shards = SlowRefusingShards(4)
    shards.answered.set()
    sink = ShardedSink(shards, max_inflight=1, home=[3, 1], first_shard=1, backoff_s=(0.05, 0.05))
    for c in range(4):
        assert sink.insert(chunk(c)) and sink.flush(1.0)
    assert shards.offers == [(1, 0), (3, 1), (1, 2), (3, 3)]  # round-robin over home only
    assert sink.stored_per_shard == [0, 8, 0, 8] and sink.stored == 16
    # Refused (the learner is behind): round the home shards, wait, round them again; never elsewhere.
    shards.refusals, shards.offers = 3, []
    assert sink.insert(chunk(9)) and sink.flush(1.0)
    assert shards.offers == [(1, 9), (3, 9), (1, 9), (3, 9)]
    assert sink.stored_per_shard == [0, 8, 0, 12]
    # A home shard down: the chunk goes on round every shard, home ones first.
    shards.down, shards.offers = frozenset({1, 3}), []
    assert sink.insert(chunk(10)) and sink.flush(1.0)
    assert shards.offers == [(3, 10), (1, 10), (0, 10)]  # dead 3, then everywhere: 1 (dead too), 0
    assert sink.stored_per_shard == [4, 8, 0, 12]
    with pytest.raises(ValueError, match="home shards"):
        ShardedSink(shards, max_inflight=1, home=[4])


# -- the collector ----------------------------------------------------------

SPEC = NetSpec(input_shape=(4,), num_actions=2, hidden=(8,))


def weights(version: int = 1) -> bytes:
    return wire.encode_weights(version, {k: np.zeros(v, np.float32) for k, v in SPEC.shapes().items()})


class Sink:
    def __init__(self):
        self.batches = []

    def insert(self, batch):
        self.batches.append(batch)
        return True


def collector(env_id="CartPole-v1", **actors):
    config = load(None, [f"actors.{k}={v}" for k, v in {"envs_per_collector": 2, "chunk_size": 64, **actors}.items()])
    return Collector(EnvConfig(id=env_id), config.actors, SPEC, 0, seed=1)


def test_a_stop_before_run_is_not_lost():
    c = collector()
    c.stop()
    c.set_weights(weights())
    finished = threading.Event()
    threading.Thread(target=lambda: (c.run(Sink()), finished.set()), daemon=True).start()
    assert finished.wait(5), "run() ignored the stop() that came first"


def test_a_stop_while_waiting_for_the_first_weights_ends_run():
    c = collector()
    finished = threading.Event()
    threading.Thread(target=lambda: (c.run(Sink()), finished.set()), daemon=True).start()
    time.sleep(0.2)
    c.stop()
    assert finished.wait(2)


def test_run_restores_the_progress_it_is_given_before_the_first_step():
    c = collector()
    c.set_weights(weights())
    stats = c.run(Sink(), progress={"env_steps": 1000, "episodes": 7, "rng": ""}, max_chunks=1)
    assert stats["env_steps"] >= 1064 and stats["episodes"] >= 7


def test_an_env_that_raises_is_rebuilt_then_named():
    c = collector(
        "tests.integration.flaky_envs:StepFails-v0", chunk_size=256
    )  # a chunk needs 128 steps: it fails first
    c.set_weights(weights())
    with pytest.raises(
        EnvFailure, match=r"StepFails-v0' raised RuntimeError: the simulator crashed in step\(\), 4 times in a row"
    ):
        c.run(Sink(), max_chunks=10)
    assert c.env_failures == 4


def test_weights_whose_q_is_not_finite_are_not_used():
    c = collector()
    c.set_weights(weights(1))
    c.run(Sink(), max_chunks=1)
    huge = {k: np.full(v, 1e6, np.float32) for k, v in SPEC.shapes().items()}  # finite, within the wire's bound...
    huge["trunk.0.weight"][:] = 1e6
    c.set_weights(wire.encode_weights(2, huge))
    c._view.net_input()[:] = 1e30  # ... but inf on these observations
    c._apply_pending_weights()
    assert c.version == 2 and c.refused_weights == 1 and c.weight_updates == 1  # still acting with version 1


# -- the learner ------------------------------------------------------------


class Starved:
    def sample(self):
        return None

    def update_priorities(self, sampled, priorities):
        raise AssertionError


class Publisher:
    def __init__(self):
        self.versions = []

    def publish(self, version, arrays):
        self.versions.append(version)


def test_a_starved_learner_publishes_again(monkeypatch):
    import learner.learner as module

    monkeypatch.setattr(module, "STARVED_PUBLISH_S", 0.1)
    config = load(None, ["learner.hidden=[8]"]).learner
    publisher = Publisher()
    learner = Learner(config, SPEC, Starved(), publisher, seed=0)
    threading.Timer(0.45, learner.stop).start()
    stats = learner.run()
    assert publisher.versions and set(publisher.versions) == {0}
    assert stats["replay/starved_publishes"] == len(publisher.versions) >= 3


def test_a_resumed_learner_updates_at_the_scheduled_rate():
    config = load(
        None,
        [
            "learner.hidden=[8]",
            "learner.lr_schedule=linear",
            "learner.lr=0.01",
            "learner.lr_final=0.001",
            "learner.lr_decay_updates=100",
        ],
    ).learner
    a = Learner(config, SPEC, Starved(), Publisher(), seed=0)
    a.updates = 50
    b = Learner(config, SPEC, Starved(), Publisher(), seed=0)
    b.load_state(a.state())
    assert b.optimizer.lr == pytest.approx(0.0055)


# -- the monitor ------------------------------------------------------------


def test_the_wall_budget_counts_earlier_sessions(tmp_path):
    config = load(None, ["run.max_wall_s=100"])
    m = RunMonitor(config, tmp_path, start_time=time.time() - 30, stream=io.StringIO(), earlier_s=65.0)
    assert m.should_stop() is None
    m = RunMonitor(config, tmp_path, start_time=time.time() - 40, stream=io.StringIO(), earlier_s=65.0)
    assert m.should_stop() == "max_wall_s"
    assert m.summary()["total_wall_s"] == pytest.approx(105.0, abs=1)


def test_a_run_may_train_on_past_its_target(tmp_path):
    m = RunMonitor(load(None, ["run.stop_on_target=false"]), tmp_path, start_time=time.time(), stream=io.StringIO())
    m.counters = Counters(env_steps=10, updates=5)
    m.on_eval({"mean_return": 500.0, "min_return": 500.0, "started": time.time(), "time": time.time()})
    assert m.should_stop() is None and m.summary()["solved"]


def test_a_failed_run_says_so_in_its_summary(tmp_path):
    m = RunMonitor(load(None), tmp_path, start_time=time.time(), stream=io.StringIO())
    m.fail("the collector 0 failed: EnvFailure: boom")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["error"].endswith("boom") and not summary["solved"]


# -- run directories ----------------------------------------------------------


def test_a_refusal_names_the_holders_pid_even_while_the_holder_is_still_writing_it(tmp_path):
    """A holder takes the lock, then writes its pid: a taker that comes between waits for the pid."""
    import fcntl
    import os

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    with open(run_dir / LOCK_FILE, "w") as held:  # taken, nothing written yet (as between flock and the write)
        fcntl.flock(held, fcntl.LOCK_EX)
        writer = threading.Timer(0.1, lambda: (held.write("4242\n"), held.flush()))
        writer.start()
        with pytest.raises(RunDirError, match=r"in use by a running qfleet \(pid 4242\)"):
            lock(run_dir)
        writer.join()
    with lock(run_dir):  # the new holder's pid replaces the old one whole (one write, padded)
        assert (run_dir / LOCK_FILE).read_text().strip() == str(os.getpid())


def test_a_directory_is_claimed_once_and_locked(tmp_path):
    run_dir = tmp_path / "run"
    with claim(run_dir):
        with pytest.raises(RunDirError, match="in use by a running qfleet"):
            claim(run_dir)
        with pytest.raises(RunDirError, match="in use"):
            lock(run_dir)
        (run_dir / "metrics.jsonl").write_text("{}\n")
    assert holds_a_run(run_dir) == ["metrics.jsonl"]
    with pytest.raises(RunDirError, match="holds an earlier run"):
        claim(run_dir)
    with claim(run_dir, force=True):
        assert not holds_a_run(run_dir)
    (aside,) = tmp_path.glob("run.old-*")
    assert (aside / "metrics.jsonl").read_text() == "{}\n"
    with lock(run_dir):  # a resume of a run no one holds
        pass


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "f.msgpack"
    write_atomic(target, b"old")

    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("os.fsync", full)
    with pytest.raises(OSError):
        write_atomic(target, b"new")
    assert target.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["f.msgpack"]


def test_a_checkpoint_that_cannot_be_written_leaves_the_previous_one(tmp_path, monkeypatch):
    progress = [{"env_steps": 1, "episodes": 0, "rng": ""}]
    checkpoint.write(
        tmp_path, wire.encode("learner_checkpoint", {"updates": 10}), RunState(10, progress, 1.0, None, "r")
    )
    real = checkpoint.write_atomic

    def fails_on_run_file(path, data):
        if path.name == "run.msgpack":
            raise OSError(28, "No space left on device")
        real(path, data)

    monkeypatch.setattr(checkpoint, "write_atomic", fails_on_run_file)
    with pytest.raises(OSError):
        checkpoint.write(
            tmp_path, wire.encode("learner_checkpoint", {"updates": 20}), RunState(20, progress, 2.0, None, "r")
        )
    _, state = checkpoint.read(tmp_path, 1)
    assert state.updates == 10
    assert sorted(p.name for p in (tmp_path / "checkpoint").iterdir()) == ["learner-10.msgpack", "run.msgpack"]


# -- --local mode -------------------------------------------------------------


def test_local_mode_checkpoints_and_resumes(tmp_path):
    overrides = [
        "run.max_env_steps=4000",
        "run.target_return=1e9",
        "replay.min_size=512",
        "run.checkpoint_period_s=0.001",
        "actors.chunk_size=512",
        "replay.rate_tolerance=2000",
        "run.keep_replay_snapshots=true",
    ]
    first = run_local(load(None, overrides), tmp_path, time.time())
    learner_state, state = checkpoint.read(tmp_path, 1)
    assert state.updates == first["learner_updates"] > 0 and state.run_id == first["run_id"]
    assert (tmp_path / snapshot_name(0)).exists()
    second = run_local(
        load(None, [*overrides[1:], "run.max_env_steps=8000"]), tmp_path, time.time(), resume=(learner_state, state)
    )
    assert second["resumed_at"]["updates"] == state.updates and second["learner_updates"] > state.updates
    assert second["env_steps"] >= 8000 and second["run_id"] == first["run_id"]
    job = LocalJob(load(None, overrides), run_id="another run")
    job.restore(tmp_path, checkpoint.read(tmp_path, 1))  # a snapshot of another run is not restored
    assert job.shards[0].size == 0
