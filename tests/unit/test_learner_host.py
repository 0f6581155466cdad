"""deploy/job/ray/learner_host.py: the learner's thread in the driver reports its end, not loses it; a learner
actor whose process dies is brought back from its last checkpoint, within a budget."""

import threading

import numpy as np
import pytest
import ray
import torch

from actors.policy import WeightsInbox
from common import wire
from common.config import LearnerConfig
from common.nets import NetSpec
from deploy.job.errors import JobError, ResourceError
from deploy.job.process.threads import WatchedThread
from deploy.job.ray.learner_host import ActorLearner, DriverLearner
from deploy.rundir.checkpoint import LEARNER_KIND

SPEC = NetSpec(input_shape=(4,), num_actions=2, hidden=(8,))


class EmptySource:
    """No batch ever ready; counts the learner's asks."""

    def __init__(self):
        self.asked = threading.Event()

    def sample(self):
        self.asked.set()
        return None

    def update_priorities(self, sampled, priorities):
        raise AssertionError("no batch was handed out")


class BrokenSource(EmptySource):
    def sample(self):
        raise ValueError("shard 0 sent a batch of obs shape (3,)")


class Publisher:
    def publish(self, version, weights):
        pass


def config(**overrides) -> LearnerConfig:
    return LearnerConfig(**{"hidden": [8], "batch_size": 4, **overrides})


def test_a_failed_loop_is_raised_by_check_naming_the_cause():
    learner = DriverLearner(config(), SPEC, BrokenSource(), Publisher(), seed=0)
    learner.start()
    learner._thread.join(5)
    with pytest.raises(JobError, match=r"the learner failed: ValueError\('shard 0 sent a batch of obs shape"):
        learner.check()
    learner.kill()


def test_a_stopped_loop_is_not_a_failure():
    source = EmptySource()
    learner = DriverLearner(config(), SPEC, source, Publisher(), seed=0)
    learner.start()
    assert source.asked.wait(5)
    learner.check()  # running: fine
    learner.stop(5)
    assert not learner._thread.is_alive()
    learner.check()  # told to stop: fine
    assert learner.stats()["updates"] == 0 and learner.stats()["replay/learner_waits"] > 0


def test_a_loop_that_ends_untold_is_a_failure():
    learner = DriverLearner(config(), SPEC, EmptySource(), Publisher(), seed=0)
    learner._learner._stop.set()  # as if run() had returned by itself
    learner._thread = WatchedThread(lambda: None, name="ended")
    learner._thread.start()
    learner._thread.join()
    with pytest.raises(JobError, match="ended before it was told to stop"):
        learner.check()


def test_state_round_trip_through_the_host():
    a = DriverLearner(config(), SPEC, EmptySource(), Publisher(), seed=0)
    b = DriverLearner(config(), SPEC, EmptySource(), Publisher(), seed=1)
    b.restore(a.save())
    for x, y in zip(a._learner.online.parameters(), b._learner.online.parameters()):
        assert np.array_equal(x.detach().numpy(), y.detach().numpy())


def test_cuda_without_a_device_is_a_resource_error(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ResourceError, match="learner.device = 'cuda' but torch sees no CUDA device"):
        DriverLearner(config(device="cuda"), SPEC, EmptySource(), Publisher(), seed=0)


def test_the_torch_import_thread_runs_niced_and_its_caller_does_not():
    """warm_up()'s import yields the CPU to Ray's start-up; the caller and the
    threads it starts later (the learner's) keep their priority. (Linux: the
    nice value is per thread there.)"""
    import os

    from deploy.job.ray.learner_host import IMPORT_NICENESS, _import_learner

    def niceness() -> int:
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    before = niceness()
    seen = {}

    def importer():
        _import_learner()
        seen["import"] = niceness()

    t = threading.Thread(target=importer)
    t.start()
    t.join()
    later = threading.Thread(target=lambda: seen.setdefault("later", niceness()))
    later.start()
    later.join()
    import sys

    assert seen["import"] == (max(before, IMPORT_NICENESS) if sys.platform == "linux" else before)
    assert niceness() == before and seen["later"] == before


# -- ActorLearner restarted in place -------------------------------------------
# A Ray stand-in: an actor call returns a thunk that ray.get runs, so each
# test scripts which of the learner's processes die.


class Thunk:
    def __init__(self, fn, process):
        self.fn, self.process = fn, process


class Method:
    def __init__(self, fn, process):
        self.remote = lambda *a: Thunk(lambda: fn(*a), process)


class FakeLearnerProcess:
    """A learner actor's process: `alive` until killed; each call on a dead one raises RayActorError."""

    def __init__(self, log: list, dies_at_once: bool = False):
        self.alive, self.updates, self.log = not dies_at_once, 0, log
        for name in ("restore", "publish", "stats", "save", "run", "stop", "latest_weights"):
            setattr(self, name, Method(lambda *a, _name=name: self._call(_name, *a), self))

    def _call(self, name, *args):
        from ray.exceptions import RayActorError

        if not self.alive:
            raise RayActorError()
        self.log.append(name)
        if name == "restore":
            self.updates = wire.decode(args[0], LEARNER_KIND)["updates"]
            return self.updates
        if name == "stats":
            return {"updates": self.updates}
        if name == "save":
            return wire.encode(LEARNER_KIND, {"updates": self.updates})
        return None


class FakeRay:
    exceptions = ray.exceptions

    @staticmethod
    def get(ref, timeout=None):
        return ref.fn()

    @staticmethod
    def kill(handle, no_restart=True):
        handle.alive = False

    @staticmethod
    def wait(refs, num_returns=1, timeout=None):
        return refs, []


@pytest.fixture
def scripted_learner(monkeypatch):
    """An ActorLearner over fake processes; `processes` lists each one made, `dies_at_once` scripts the new ones."""
    import deploy.job.ray.learner_host as host

    monkeypatch.setattr(host, "ray", FakeRay)
    script = {"dies_at_once": False, "processes": [], "log": []}

    def create(self):
        p = FakeLearnerProcess(script["log"], dies_at_once=script["dies_at_once"] and bool(script["processes"]))
        script["processes"].append(p)
        return p

    monkeypatch.setattr(ActorLearner, "_create", create)
    rewinds = []
    learner = ActorLearner(
        None, SPEC, None, None, 0, options={}, before_publish=lambda: rewinds.append(len(script["log"]))
    )
    return learner, script, rewinds


def test_a_dead_learner_comes_back_from_its_last_checkpoint_and_counts_the_updates_lost(scripted_learner):
    learner, script, rewinds = scripted_learner
    first = script["processes"][0]
    learner.publish()
    learner.start()
    first.updates = 400
    saved = learner.save()  # the checkpoint at 400 updates
    first.updates = 650
    assert learner.stats()["updates"] == 650
    first.alive = False  # SIGKILL
    assert learner.stats()["updates"] == 400  # a new process, restored from the checkpoint
    assert len(script["processes"]) == 2 and learner.handle is script["processes"][1]
    assert learner.report() == {"restarts": 1, "updates_lost": [250]}
    # On the new process: restored, the collectors rewound, then published and its loop started.
    assert script["log"][-3:] == ["restore", "publish", "stats"] and rewinds == [len(script["log"]) - 2]
    assert learner._loop.process is script["processes"][1]
    assert wire.decode(saved, LEARNER_KIND)["updates"] == 400


def test_a_learner_that_dies_before_its_first_checkpoint_comes_back_fresh(scripted_learner):
    learner, script, _ = scripted_learner
    learner.start()
    script["processes"][0].updates = 30
    learner.stats()
    script["processes"][0].alive = False
    learner.check()  # its loop's call failed: brought back here
    assert learner.report() == {"restarts": 1, "updates_lost": [30]}
    assert "restore" not in script["log"]  # nothing to restore: a fresh learner


def test_a_learner_that_keeps_dying_stops_the_job_in_one_line(scripted_learner):
    learner, script, _ = scripted_learner
    learner.start()
    script["dies_at_once"] = True  # every new process dies before it answers
    script["processes"][0].alive = False
    with pytest.raises(JobError, match=r"^the learner keeps dying: 3 restarts in a row without an update") as e:
        learner.stats()
    assert "\n" not in str(e.value)
    assert learner.restarts == 3


def test_a_collector_takes_a_restored_learners_lower_version_only_after_a_rewind():
    inbox = WeightsInbox(SPEC)
    weights = {k: np.zeros(v, np.float32) for k, v in SPEC.shapes().items()}
    inbox.put(wire.encode_weights(650, weights))
    assert inbox.take() is not None and inbox.version == 650
    inbox.put(wire.encode_weights(400, weights))
    assert inbox.take() is None and inbox.version == 650  # an older version: refused
    inbox.rewind()
    inbox.put(wire.encode_weights(400, weights))
    assert inbox.take() is not None and inbox.version == 400
