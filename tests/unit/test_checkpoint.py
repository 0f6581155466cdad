"""Checkpoints: a learner continues exactly; a damaged file is refused by name."""

import json

import numpy as np
import pytest
import torch

from actors.collector import Collector
from common.config import load
from deploy.job.local import build_local
from deploy.rundir import checkpoint
from deploy.rundir.checkpoint import CheckpointError, RunState
from deploy.rundir.layout import CONFIG_FILE


def trained_learner(updates=25):
    config = load(None, ["replay.min_size=500", "learner.target_period=7", "run.seed=3"])
    collectors, replay, learner, _ = build_local(config)
    learner.publish()
    for _ in range(6):
        for c in collectors:
            replay.insert(c.collect())
    while learner.updates < updates:
        assert learner.step() is not None
    return config, collectors, replay, learner


def test_learner_state_round_trip_continues_identically():
    config, _, replay, learner = trained_learner()
    _, _, fresh, _ = build_local(config)
    fresh.load_state(learner.state())
    assert fresh.updates == learner.updates
    for a, b in zip(learner.target.parameters(), fresh.target.parameters()):
        assert torch.equal(a, b)
    batch = replay.sample()
    learner._update(batch)
    fresh._update(batch)  # same Adam moments and step count -> the same next parameters
    for a, b in zip(learner.online.parameters(), fresh.online.parameters()):
        assert torch.allclose(a, b, atol=1e-7)


def test_learner_refuses_a_state_for_another_network():
    config, _, _, learner = trained_learner()
    other = load(None, ["replay.min_size=500", "learner.hidden=[32]"])
    _, _, small, _ = build_local(other)
    before = [p.detach().clone() for p in small.online.parameters()]
    with pytest.raises(Exception, match="shape|parameters"):
        small.load_state(learner.state())
    assert all(torch.equal(a, b) for a, b in zip(before, small.online.parameters()))


def test_learner_refuses_a_finite_but_absurd_weight_and_changes_nothing():
    """A weight of 1e30 is finite, and gives every collector inf Q values: refused at the door."""
    from common import wire

    config, _, _, learner = trained_learner()
    body = wire.decode(learner.state(), "learner_checkpoint")
    name = next(iter(body["online"]))
    body["online"][name] = np.full_like(body["online"][name], 1e30)
    _, _, fresh, _ = build_local(config)
    before = [p.detach().clone() for p in fresh.online.parameters()]
    with pytest.raises(wire.WireError, match=f"online: {name}: values beyond"):
        fresh.load_state(wire.encode("learner_checkpoint", body))
    assert all(torch.equal(a, b) for a, b in zip(before, fresh.online.parameters()))


def test_collector_progress_restores_counters_and_exploration_rng():
    config, collectors, _, _ = trained_learner()
    c = collectors[0]
    saved = c.progress()
    draws = c._rng.random(5)
    other = Collector(config.env, config.actors, c.spec, 0, seed=999)
    other.restore_progress(saved)
    assert other.env_steps == c.env_steps and other.episodes == c.episodes
    np.testing.assert_array_equal(other._rng.random(5), draws)


@pytest.fixture
def run_dir(tmp_path):
    config, collectors, _, learner = trained_learner()
    (tmp_path / CONFIG_FILE).write_text(json.dumps(config.to_dict()))
    state = RunState(learner.updates, [c.progress() for c in collectors], 12.5, 99.0)
    checkpoint.write(tmp_path, learner.state(), state)
    return tmp_path, config, state


def test_checkpoint_round_trip(run_dir):
    path, config, state = run_dir
    learner_state, read = checkpoint.read(path, config.actors.num_collectors)
    assert read == state
    assert checkpoint.read_config(path) == config


def learner_file(path):
    (found,) = (path / "checkpoint").glob("learner-*.msgpack")
    return found


@pytest.mark.parametrize("name", ["run.msgpack", "learner-"])
@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty", "foreign"])
def test_damaged_checkpoint_file_is_refused_naming_it(run_dir, name, damage):
    path, config, _ = run_dir
    target = path / "checkpoint" / name if name == "run.msgpack" else learner_file(path)
    data = target.read_bytes()
    target.write_bytes(
        {
            "truncate": data[: len(data) // 2],
            "garbage": b"\x93\x01\x02" * 50,
            "empty": b"",
            "foreign": json.dumps({"not": "ours"}).encode(),
        }[damage]
    )
    with pytest.raises(CheckpointError, match=name):
        checkpoint.read(path, config.actors.num_collectors)


def test_mismatched_learner_and_run_files_are_refused(run_dir, tmp_path_factory):
    path, config, state = run_dir
    _, _, _, other = trained_learner(updates=40)  # a learner at another update count
    learner_file(path).write_bytes(other.state())
    with pytest.raises(CheckpointError, match="interrupted write"):
        checkpoint.read(path, config.actors.num_collectors)


def test_a_crash_between_the_two_writes_leaves_the_previous_checkpoint(run_dir):
    path, config, state = run_dir
    _, _, _, newer = trained_learner(updates=40)
    # The new learner file lands, then the process dies before run.msgpack is rewritten.
    (path / "checkpoint" / "learner-40.msgpack").write_bytes(newer.state())
    learner_state, read = checkpoint.read(path, config.actors.num_collectors)
    assert read == state  # still the earlier, complete checkpoint


def test_missing_checkpoint_and_bad_config_are_named(tmp_path):
    with pytest.raises(CheckpointError, match=CONFIG_FILE):
        checkpoint.read_config(tmp_path)
    (tmp_path / CONFIG_FILE).write_text('{"learner": {"lr": -1}}')
    with pytest.raises(CheckpointError, match="learner.lr"):
        checkpoint.read_config(tmp_path)
    with pytest.raises(CheckpointError, match="run.msgpack"):
        checkpoint.read(tmp_path, 2)


def test_bad_rng_state_in_checkpoint_is_refused(run_dir):
    path, config, state = run_dir
    bad = RunState(state.updates, [{**c, "rng": '{"x": 1}'} for c in state.collectors], 1.0, None)
    learner_state = learner_file(path).read_bytes()
    checkpoint.write(path, learner_state, bad)
    with pytest.raises(CheckpointError, match="bit-generator"):
        checkpoint.read(path, config.actors.num_collectors)


def test_the_driver_reads_learner_files_under_the_learners_own_kind():
    from learner.learner import CHECKPOINT_KIND

    assert checkpoint.LEARNER_KIND == CHECKPOINT_KIND


def test_a_learner_file_that_is_a_device_or_too_large_is_refused_naming_it(run_dir, monkeypatch):
    """A link to /dev/zero never ends, a huge file does not fit: neither is read whole."""
    run_dir, config, _ = run_dir
    n = config.actors.num_collectors
    checkpoint.read(run_dir, n)
    learner_file = next((run_dir / "checkpoint").glob("learner-*.msgpack"))
    monkeypatch.setattr(checkpoint, "max_file_bytes", lambda: learner_file.stat().st_size - 1)
    with pytest.raises(CheckpointError, match=f"{learner_file.name}: .*larger than a run file this machine can load"):
        checkpoint.read(run_dir, n)
    monkeypatch.undo()
    learner_file.unlink()
    learner_file.symlink_to("/dev/zero")
    with pytest.raises(CheckpointError, match=f"{learner_file.name}: not a regular file"):
        checkpoint.read(run_dir, n)
