"""The replay actor's wire boundary: malformed payloads change nothing."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import wire
from common.batch import TransitionBatch
from common.config import ReplayConfig
from replay.shard import ReplayError
from replay.wire_shard import WireShard, decode_sample, encode_priorities


def batch(n, obs_dim=4, reward=1.0):
    return TransitionBatch(
        obs=np.ones((n, obs_dim), np.float32),
        action=np.zeros(n, np.int64),
        reward=np.full(n, reward, np.float32),
        next_obs=np.ones((n, obs_dim), np.float32),
        discount=np.full(n, 0.99, np.float32),
        priority=np.ones(n, np.float32),
        policy_version=np.zeros(n, np.int64),
    )


@pytest.fixture
def shard():
    s = WireShard(ReplayConfig(num_shards=1, capacity=100, min_size=10, samples_per_insert=0.0), (4,), seed=0)
    assert s.insert(wire.encode_batch(batch(20)), 20) == 20
    return s


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_are_refused_with_wire_error_and_change_nothing(data):
    s = WireShard(ReplayConfig(num_shards=1, capacity=100, min_size=10, samples_per_insert=0.0), (4,), seed=0)
    s.insert(wire.encode_batch(batch(20)), 20)
    before = s.shard.snapshot()
    for call in (lambda d: s.insert(d, 5), s.update_priorities):
        with pytest.raises(wire.WireError):
            call(data)
    assert s.shard.snapshot() == before


@pytest.mark.parametrize(
    "bad",
    [
        batch(5, obs_dim=3),  # wrong obs shape for this shard
        batch(5, reward=float("nan")),  # NaN reward
        batch(5, reward=float("inf")),  # inf reward
        batch(5, reward=1e31),  # no env pays this
    ],
)
def test_bad_batches_are_refused_and_change_nothing(shard, bad):
    before = shard.shard.snapshot()
    with pytest.raises((ReplayError, wire.WireError)):
        shard.insert(wire.encode_batch(bad), len(bad))
    assert shard.shard.snapshot() == before


def test_unknown_schema_version_is_refused(shard):
    before = shard.shard.snapshot()
    payload = wire.encode("batch", wire.batch_to_body(batch(5)), version=99)
    with pytest.raises(wire.WireError, match="version"):
        shard.insert(payload, 5)
    assert shard.shard.snapshot() == before


def test_sample_document_round_trip_and_priority_update(shard):
    stats, drawn = decode_sample(shard.sample(8))
    assert stats["size"] == 20 and drawn is not None
    keys, got, probs = drawn
    assert len(keys) == len(got) == len(probs) == 8
    assert shard.update_priorities(encode_priorities(keys, np.full(8, 5.0))) == 8
    with pytest.raises(ReplayError):
        shard.update_priorities(encode_priorities(keys, np.full(8, np.nan)))


def test_an_action_the_env_does_not_have_is_refused():
    s = WireShard(
        ReplayConfig(num_shards=1, capacity=100, min_size=10, samples_per_insert=0.0), (4,), seed=0, num_actions=2
    )
    bad = batch(5)
    bad.action[2] = 2  # CartPole has actions 0 and 1
    with pytest.raises(ReplayError, match="must be < 2"):
        s.insert(wire.encode_batch(bad), 5)
    assert s.shard.size == 0


def test_a_chunk_the_limiter_refuses_is_not_even_decoded():
    cfg = ReplayConfig(num_shards=1, capacity=100, min_size=10, samples_per_insert=1.0, rate_tolerance=20)
    s = WireShard(cfg, (4,), seed=0)
    assert s.insert(wire.encode_batch(batch(30)), 30) == 30  # 20 beyond min_size: deficit 20
    assert s.insert(b"not even msgpack", 5) == 0  # refused by the limiter first: no WireError
    assert s.shard.stats()["refused_inserts"] == 1
    with pytest.raises(ReplayError, match="holds 5 transitions, the call says 7"):
        s.shard.sample(10)
        s.insert(wire.encode_batch(batch(5)), 7)
