"""deploy/learner_host.py: the learner's thread in the driver reports its end, not loses it."""

import threading

import numpy as np
import pytest
import torch

from common.config import LearnerConfig
from common.nets import NetSpec
from deploy.errors import JobError, ResourceError
from deploy.learner_host import DriverLearner
from deploy.threads import WatchedThread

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

    from deploy.learner_host import IMPORT_NICENESS, _import_learner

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
