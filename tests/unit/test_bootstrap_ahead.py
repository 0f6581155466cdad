"""learner.parallel_bootstrap (learner/bootstrap_ahead.py): the next batch's
bootstrap is computed in a second thread while this batch's update runs. The
learner's updates are those of a serial one whose double-DQN action choice for
update k uses the online network as it was after update k - 2 (one update older
than its own), through target updates and a checkpoint restore."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from common.batch import SampledBatch, TransitionBatch
from common.config import ConfigError, LearnerConfig, from_dict
from common.nets import ARCHITECTURES, NetSpec
from learner.learner import Learner
from tests.unit.test_backprop import FixedSource, NoPublisher

torch.set_num_threads(1)

SPEC = NetSpec((2, 6, 6), 3, (16,), conv=ARCHITECTURES["small_cnn"], atoms=5)
N = 32


def conv_batch(rng: np.random.Generator) -> SampledBatch:
    batch = TransitionBatch(
        obs=rng.integers(0, 2, (N, 2, 6, 6)).astype(np.uint8),
        action=rng.integers(0, 3, N).astype(np.int64),
        reward=rng.normal(size=N).astype(np.float32),
        next_obs=rng.integers(0, 2, (N, 2, 6, 6)).astype(np.uint8),
        discount=np.where(rng.random(N) < 0.2, 0.0, 0.9).astype(np.float32),
        priority=np.ones(N, np.float32),
        policy_version=np.zeros(N, np.int64),
    )
    return SampledBatch(shard=0, keys=np.arange(N), batch=batch, weights=rng.uniform(0.2, 1.0, N).astype(np.float32))


def learner(ahead: bool, batches: list[SampledBatch]) -> Learner:
    # A large step, so one update's difference in parameters changes double DQN's action choices.
    config = LearnerConfig(batch_size=N, hidden=[16], atoms=5, lr=0.05, target_period=3, parallel_bootstrap=ahead)
    return Learner(config, SPEC, FixedSource(batches), NoPublisher(), seed=3)


class LaggedChoice:
    """A serial learner's bootstrap, its action choice made by the online network after update k - 2."""

    def __init__(self, serial: Learner):
        self.serial, self.history = serial, [copy.deepcopy(serial.online)]  # history[j]: after update j

    def __call__(self, next_obs):
        k = self.serial.updates + 1  # the update this bootstrap is for
        with torch.no_grad():
            return self.serial.target.head_outputs(next_obs), self.history[max(k - 2, 0)](next_obs)

    def after_update(self):
        self.history.append(copy.deepcopy(self.serial.online))


def assert_same_parameters(a: Learner, b: Learner) -> None:
    for (name, p), q in zip(a.online.named_parameters(), b.online.parameters()):
        assert torch.equal(p, q), name
    for p, q in zip(a.target.parameters(), b.target.parameters()):
        assert torch.equal(p, q)


def test_the_updates_are_a_serial_learners_whose_action_choice_is_one_update_older():
    batches = [conv_batch(np.random.default_rng(i)) for i in range(3)]
    ahead, reference, plain = learner(True, batches), learner(False, batches), learner(False, batches)
    lagged = LaggedChoice(reference)
    reference._bootstrap = lagged  # type: ignore[method-assign]
    for step in range(8):  # target updates at 3 and 6
        metrics = ahead.step()
        assert metrics is not None and metrics == reference.step(), step
        lagged.after_update()
        plain_metrics = plain.step()
        if step == 0:
            assert metrics == plain_metrics  # the first update bootstraps with its own parameters
        assert_same_parameters(ahead, reference)
    # The lag is real: a serial learner choosing with its own parameters has moved elsewhere.
    assert not all(torch.equal(p, q) for p, q in zip(ahead.online.parameters(), plain.online.parameters()))


def test_a_restored_checkpoint_drops_the_bootstrap_begun_with_the_replaced_networks():
    batches = [conv_batch(np.random.default_rng(i)) for i in range(3)]
    trained = learner(False, batches)
    for _ in range(4):
        trained.step()
    ahead, reference = learner(True, batches), learner(False, batches)
    for _ in range(2):
        ahead.step()
    ahead.load_state(trained.state())
    reference.load_state(trained.state())
    assert ahead._held is None and not ahead._ahead.running
    # From the checkpoint on, its first update bootstraps with the restored parameters, as a serial one does.
    ahead.source.i = reference.source.i = 0
    assert ahead.step() == reference.step()
    assert_same_parameters(ahead, reference)


def test_parallel_bootstrap_with_noisy_nets_is_refused_naming_the_key():
    with pytest.raises(ConfigError, match=r"learner\.parallel_bootstrap: not with learner\.noisy"):
        from_dict({"env": {"id": "CartPole-v1"}, "learner": {"parallel_bootstrap": True, "noisy": True}})
