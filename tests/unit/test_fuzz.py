"""Every decoder of outside data raises only RefusedInput, and what it refuses changes nothing.

Inputs are valid documents with parts replaced at random (any msgpack value,
arrays of any dtype, shape or length, numbers at their extremes), as well as
plain random bytes: wire batches, priority updates, sample answers, weights,
replay snapshots, learner and run checkpoints, and configs.
"""

from __future__ import annotations

import io
import json
import math
import warnings

import msgpack
import numpy as np
import pytest
from batches import random_batch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from actors.policy import WeightsInbox
from common import wire
from common.batch import TransitionBatch
from common.config import LearnerConfig, ReplayConfig, from_dict, load
from common.errors import RefusedInput
from common.nets import NetSpec
from deploy.rundir import checkpoint
from deploy.rundir.checkpoint import RunState
from learner.learner import Learner
from replay.shard import ReplayShard
from replay.wire_shard import WireShard, decode_sample, encode_priorities

SPEC = NetSpec(input_shape=(4,), num_actions=2, hidden=(8,))
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def batch(n: int = 6) -> TransitionBatch:
    return random_batch(n, 4, seed=n, policy_version=np.arange(n, dtype=np.int64))


# -- mutations of valid documents ------------------------------------------

dtypes = st.sampled_from(
    ["float32", "float64", "int64", "int32", "uint8", "uint32", "uint64", "bool", "float16", "complex64"]
)
shapes = st.lists(st.integers(0, 5), max_size=3)


@st.composite
def arrays(draw):
    """An array extension: consistent or not (header and data drawn apart)."""
    dtype, shape = draw(dtypes), draw(shapes)
    if draw(st.booleans()) and dtype in wire.DTYPES:
        values = draw(st.sampled_from([0, 1, -1, 255, 2**31, -(2**40), 1e30, -1e30, math.nan, math.inf, 0.5]))
        try:
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                array = np.full(shape, values).astype(dtype)
        except (OverflowError, ValueError):
            array = np.zeros(shape, dtype)
        return msgpack.ExtType(1, msgpack.packb([dtype, list(shape), array.tobytes()], use_bin_type=True))
    header = [
        dtype,
        draw(
            st.one_of(
                st.just(list(shape)),
                st.integers(-(2**63), 2**63 - 1),
                st.none(),
                st.lists(st.integers(-3, 9), max_size=3),
            )
        ),
    ]
    return msgpack.ExtType(
        draw(st.sampled_from([1, 1, 2])), msgpack.packb([*header, draw(st.binary(max_size=40))], use_bin_type=True)
    )


scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.sampled_from([0, -1, 2**40, 2**62]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.binary(max_size=8),
)
# Arrays as often as everything else together: a field compared with == or
# measured with len() is where an array in the wrong place breaks a decoder.
values = st.one_of(
    arrays(),
    st.recursive(
        st.one_of(scalars, arrays()),
        lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
        max_leaves=6,
    ),
)


def _nodes(tree, path=()):
    yield path
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _nodes(v, (*path, k))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            yield from _nodes(v, (*path, i))


def _replace(tree, path, value):
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(tree, dict):
        return {**tree, head: _replace(tree[head], rest, value)}
    return [_replace(v, rest, value) if i == head else v for i, v in enumerate(tree)]


@st.composite
def mutated(draw, document: bytes):
    """The document with 1-3 of its parts (the envelope included) replaced."""
    tree = msgpack.unpackb(document, raw=False, strict_map_key=False)
    for _ in range(draw(st.integers(1, 3))):
        by_depth: dict[int, list] = {}
        for path in _nodes(tree):
            by_depth.setdefault(len(path), []).append(path)
        depth = draw(st.sampled_from(sorted(by_depth)))  # the envelope is as likely a target as a deep field
        path = draw(st.sampled_from(by_depth[depth]))
        tree = _replace(tree, path, draw(values))
    try:
        return msgpack.packb(tree, use_bin_type=True)
    except (OverflowError, TypeError, ValueError):
        return document[: draw(st.integers(0, len(document)))]  # unpackable mutation: a truncation instead


@st.composite
def mutated_stream(draw, stream: bytes):
    """A stream of documents (a snapshot) with one of them mutated, or dropped, or repeated."""
    docs = [
        msgpack.packb(d, use_bin_type=True)
        for d in msgpack.Unpacker(io.BytesIO(stream), raw=False, strict_map_key=False)
    ]
    i = draw(st.integers(0, len(docs) - 1))
    action = draw(st.sampled_from(["mutate", "mutate", "drop", "repeat"]))
    if action == "mutate":
        docs[i] = draw(mutated(docs[i]))
    elif action == "drop":
        del docs[i]
    else:
        docs.insert(i, docs[i])
    return b"".join(docs)


def refused_or_fine(call) -> bool:
    """True if call() raised RefusedInput, False if it returned; anything else fails the test."""
    try:
        call()
    except RefusedInput:
        return True
    return False


# -- the decoders ----------------------------------------------------------

BATCH_DOC = wire.encode_batch(batch())
PRIORITIES_DOC = encode_priorities(np.arange(4, dtype=np.int64), np.ones(4))


def fresh_shard() -> WireShard:
    s = WireShard(
        ReplayConfig(num_shards=1, capacity=32, min_size=4, samples_per_insert=0.0), (4,), seed=0, num_actions=2
    )
    s.insert(wire.encode_batch(batch(10)), 10)
    return s


def shard_state(s: WireShard):
    return s.shard.snapshot(), {k: v for k, v in s.shard.stats().items()}


@FUZZ
@given(st.data())
def test_inserts_and_priority_updates(data):
    s = fresh_shard()
    before = shard_state(s)
    payload = data.draw(st.one_of(mutated(BATCH_DOC), st.binary(max_size=200)))
    n = data.draw(st.sampled_from([6, 0, 7, -1]))
    if refused_or_fine(lambda: s.insert(payload, n)):
        assert shard_state(s)[0] == before[0]
    keys = s.shard.sample(4)[0]
    good = encode_priorities(keys, np.ones(4))
    payload = data.draw(st.one_of(mutated(good), mutated(PRIORITIES_DOC), st.binary(max_size=100)))
    before = s.shard.snapshot()
    if refused_or_fine(lambda: s.update_priorities(payload)):
        assert s.shard.snapshot() == before


@FUZZ
@given(st.data())
def test_sample_answers(data):
    good = fresh_shard().sample(4)
    payload = data.draw(st.one_of(mutated(good), st.binary(max_size=200)))
    try:
        stats, drawn = decode_sample(payload)
    except RefusedInput:
        return
    if drawn is not None:  # what is accepted is usable: weights finite, keys int64
        keys, got, probs = drawn
        assert keys.dtype == np.int64 and np.all((probs > 0) & (probs <= 1))


WEIGHTS_DOC = wire.encode_weights(3, {k: np.ones(v, np.float32) for k, v in SPEC.shapes().items()})


@FUZZ
@given(st.data())
def test_weights(data):
    inbox = WeightsInbox(SPEC)
    inbox.put(WEIGHTS_DOC)
    net = inbox.take()
    payload = data.draw(st.one_of(mutated(WEIGHTS_DOC), st.binary(max_size=200)))
    inbox.put(payload)
    try:
        taken = inbox.take()
    except RefusedInput:
        assert inbox.version == 3  # the network in use stays
        return
    assert net is not None
    if taken is not None:  # accepted: the right names and shapes, finite and bounded values
        assert np.all(np.isfinite(taken(np.ones((2, 4), np.float32))))


SNAPSHOT_SHARD = fresh_shard().shard
SNAPSHOT_DOC = SNAPSHOT_SHARD.snapshot()


@FUZZ
@given(st.data())
def test_replay_snapshots(data):
    target = ReplayShard(
        ReplayConfig(num_shards=1, capacity=32, min_size=4, samples_per_insert=0.0), (4,), seed=1, num_actions=2
    )
    target.insert(batch(3))
    before = target.snapshot(), target.stats()
    payload = data.draw(st.one_of(mutated_stream(SNAPSHOT_DOC), st.binary(max_size=200)))
    if refused_or_fine(lambda: target.load_snapshot(payload)):
        assert (target.snapshot(), target.stats()) == before


LEARNER = Learner(LearnerConfig(hidden=[8], batch_size=4), SPEC, source=None, publisher=None, seed=0)
LEARNER_DOC = LEARNER.state()


@FUZZ
@given(st.data())
def test_learner_checkpoints(data):
    before = LEARNER.state()
    payload = data.draw(st.one_of(mutated(LEARNER_DOC), st.binary(max_size=200)))
    if refused_or_fine(lambda: LEARNER.load_state(payload)):
        assert LEARNER.state() == before  # nothing half-loaded
    else:
        LEARNER.load_state(LEARNER_DOC)


RUN_DOC = wire.encode(
    checkpoint.RUN_KIND,
    {
        "learner_file": "learner-0.msgpack",
        "updates": 0,
        "elapsed_s": 1.5,
        "best_eval_return": None,
        "run_id": "r",
        "collectors": [
            {"env_steps": 10, "episodes": 1, "rng": json.dumps(np.random.default_rng(0).bit_generator.state)}
        ],
    },
)


@FUZZ
@given(st.data())
def test_run_checkpoints(tmp_path_factory, data):
    run_dir = tmp_path_factory.mktemp("run")
    checkpoint.write(run_dir, LEARNER_DOC, RunState(0, [{"env_steps": 10, "episodes": 1, "rng": ""}], 1.5, None, "r"))
    (run_dir / "checkpoint" / "run.msgpack").write_bytes(
        data.draw(st.one_of(mutated(RUN_DOC), st.binary(max_size=200)))
    )
    try:
        _, state = checkpoint.read(run_dir, 1)
    except RefusedInput:
        return
    assert all(c["env_steps"] >= 0 for c in state.collectors)


config_values = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=3),
        st.dictionaries(
            st.sampled_from(
                ["env", "actors", "replay", "learner", "run", "id", "lr", "capacity", "hidden", "kwargs", "x"]
            ),
            inner,
            max_size=4,
        ),
    ),
    max_leaves=8,
)


@FUZZ
@given(config_values)
def test_configs(data):
    try:
        from_dict(data)
    except RefusedInput:
        pass


@FUZZ
@given(st.binary(max_size=300))
def test_config_files(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("cfg") / "job.toml"
    path.write_bytes(data)
    try:
        load(path)
    except RefusedInput:
        pass


@pytest.mark.parametrize(
    "name", ["learner-1.msgpack\0x", "../learner-1.msgpack", "learner-1.msgpack/..", "learner-x.msgpack"]
)
def test_a_learner_file_name_that_is_not_ours_is_refused(tmp_path, name):
    checkpoint.write(tmp_path, LEARNER_DOC, RunState(0, [{"env_steps": 1, "episodes": 0, "rng": ""}], 0.0, None, "r"))
    body = wire.decode((tmp_path / "checkpoint" / "run.msgpack").read_bytes(), checkpoint.RUN_KIND)
    (tmp_path / "checkpoint" / "run.msgpack").write_bytes(
        wire.encode(checkpoint.RUN_KIND, {**body, "learner_file": name})
    )
    with pytest.raises(checkpoint.CheckpointError, match="not a learner file name"):
        checkpoint.read(tmp_path, 1)


# -- image chunks ------------------------------------------------------------

from common.batch import FrameChunk  # noqa: E402
from common.spaces import ObsSpec  # noqa: E402

IMAGE = ObsSpec("image", (1, 4, 4), "uint8", stack=2, layout="chw", scale=1 / 255)


def image_chunk(compressed: bool) -> FrameChunk:
    from common import framecodec

    rng = np.random.default_rng(1)
    frames = rng.integers(0, 255, (5, 1, 4, 4)).astype(np.uint8)
    blob, sizes = framecodec.compress(frames) if compressed else (None, None)
    n = 4
    return FrameChunk(
        frames=None if compressed else frames,
        lz4=blob,
        lz4_sizes=sizes,
        frame_ids=np.arange(10, 15, dtype=np.int64),
        source=0,
        obs_frames=np.array([[-1, 0], [0, 1], [1, 2], [2, 3]], np.int32),
        next_obs_frames=np.array([[0, 1], [1, 2], [2, 3], [3, 4]], np.int32),
        action=np.zeros(n, np.int64),
        reward=np.ones(n, np.float32),
        discount=np.full(n, 0.9, np.float32),
        priority=np.ones(n, np.float32),
        policy_version=np.zeros(n, np.int64),
    )


def image_shard(compression: str) -> WireShard:
    config = ReplayConfig(num_shards=1, capacity=32, min_size=4, samples_per_insert=0.0, compression=compression)
    s = WireShard(config, IMAGE, seed=0, num_actions=2)
    s.insert(wire.encode_chunk(image_chunk(compression == "lz4")), 4)
    return s


@FUZZ
@given(st.data())
def test_image_chunks(data):
    compression = data.draw(st.sampled_from(["none", "lz4"]))
    s = image_shard(compression)
    before = s.shard.snapshot()
    good = wire.encode_chunk(image_chunk(data.draw(st.booleans())))
    payload = data.draw(st.one_of(mutated(good), st.binary(max_size=200)))
    if refused_or_fine(lambda: s.insert(payload, 4)):
        assert s.shard.snapshot() == before
    else:  # accepted: what it stored can be sampled
        keys, batch, probs = s.shard.sample(8)
        assert batch.obs.shape == (8, 2, 4, 4) and batch.obs.dtype == np.uint8


@FUZZ
@given(st.data())
def test_image_sample_answers(data):
    good = image_shard(data.draw(st.sampled_from(["none", "lz4"]))).sample(4)
    payload = data.draw(st.one_of(mutated(good), st.binary(max_size=200)))
    try:
        _, drawn = decode_sample(payload)
    except RefusedInput:
        return
    if drawn is not None:
        keys, batch, probs = drawn
        assert batch.obs.dtype in (np.uint8, np.float32) and batch.obs.shape[0] == len(keys)
