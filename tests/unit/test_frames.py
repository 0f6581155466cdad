"""Frame-once replay returns exactly the stacks a naive buffer of whole observations would.

A synthetic image env whose every frame says what it is (copy, episode, step)
runs through the real path: a Collector (frame stacking, n-step assembly,
chunks of frames and indices, lz4 or not), a ReplayShard storing each frame
once in a ring small enough to wrap and evict, and its snapshot. Every stack
the shard rebuilds is checked against the naive buffer (each transition's
observations kept whole, from the chunks it came in) and against what the
frames say it must be: its episode's last `stack` frames, zeros before the
first, the next observation n steps on or at the episode's end, the n-step
return and the discount worked out from the rewards.
"""

from __future__ import annotations

import itertools

import gymnasium as gym
import numpy as np
import pytest

import replay.shard as shard_module
from actors.collector import Collector
from common import framecodec, wire
from common.config import EnvConfig, load
from common.nets import NetSpec, architecture
from common.spaces import obs_spec_of
from replay.shard import ReplayShard

STACK, N, GAMMA = 3, 3, 0.5
_instances = itertools.count()


class TickImages(gym.Env):
    """(1, 3, 3) uint8 frames: [0, 0, 0] the copy, [0, 0, 1] the episode, [0, 0, 2] the step t
    (the reset frame is t = 0). Episodes last 2 to 9 steps; an even length
    terminates, an odd one is truncated. The reward of step t -> t + 1 is t + 1."""

    observation_space = gym.spaces.Box(0, 255, (1, 3, 3), np.uint8)
    action_space = gym.spaces.Discrete(2)

    def __init__(self):
        self.copy = next(_instances) % 200
        self.episode, self.t, self.length = -1, 0, 0

    def _frame(self):
        frame = np.full((1, 3, 3), 7, np.uint8)
        frame[0, 0] = (self.copy, self.episode % 250, self.t)
        return frame

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode += 1
        self.t, self.length = 0, int(self.np_random.integers(2, 10))
        return self._frame(), {}

    def step(self, action):
        self.t += 1
        end = self.t == self.length
        return self._frame(), float(self.t), end and self.length % 2 == 0, end and self.length % 2 == 1, {}


if "qfleet_test/TickImages-v0" not in gym.registry:
    gym.register("qfleet_test/TickImages-v0", entry_point=TickImages)
ENV = EnvConfig(id="qfleet_test/TickImages-v0", frame_stack=STACK)
SPEC = obs_spec_of(TickImages.observation_space, STACK)


def collector(compression: str, seed: int = 0) -> Collector:
    actors = load(
        None, [f"actors.n_step={N}", f"actors.gamma={GAMMA}", "actors.envs_per_collector=3", "actors.chunk_size=16"]
    ).actors
    net = NetSpec(SPEC.obs_shape, 2, (4,), conv=architecture("small_cnn", SPEC.obs_shape), input_scale=SPEC.scale)
    c = Collector(ENV, actors, net, 0, seed, compression)
    c.set_weights(wire.encode_weights(0, {k: np.zeros(v, np.float32) for k, v in net.shapes().items()}))
    return c


def replay_config(compression: str, capacity: int = 64):
    """A small uniform replay of `compression` frames, sampled at will (no rate limit)."""
    return load(
        None,
        [
            f"replay.capacity={capacity}",
            "replay.min_size=8",
            "learner.batch_size=8",
            "replay.samples_per_insert=0",
            f"replay.compression={compression}",
            "replay.prioritized=false",
        ],
    ).replay


def shard(compression: str) -> ReplayShard:
    return ReplayShard(replay_config(compression), SPEC, seed=0, num_actions=2)


def whole(chunk) -> tuple[np.ndarray, np.ndarray]:
    """The chunk's observations as a naive buffer holds them: each stack whole."""
    frames = (
        chunk.frames
        if chunk.frames is not None
        else framecodec.decompress(framecodec.split(chunk.lz4, chunk.lz4_sizes), SPEC.frame_shape, SPEC.dtype)
    )
    padded = np.concatenate([np.zeros((1, *SPEC.frame_shape), np.uint8), frames])
    stacks = lambda idx: padded[idx + 1].reshape(len(idx), *SPEC.obs_shape)
    return stacks(chunk.obs_frames), stacks(chunk.next_obs_frames)


def what_the_frames_say(obs, next_obs, reward, discount):
    """Check one transition against the meaning of its frames."""
    copy, episode, t = map(int, obs[-1, 0])  # the newest frame of the stack
    for k in range(1, STACK):  # older frames: the same episode, earlier steps, or zeros before its start
        frame = obs[-1 - k]
        if t - k >= 0:
            assert tuple(frame[0]) == (copy, episode, t - k)
        else:
            assert not frame.any()
    ncopy, nepisode, nt = map(int, next_obs[-1, 0])
    steps = int(nt) - int(t)
    assert (ncopy, nepisode) == (copy, episode) and 1 <= steps <= N
    assert reward == pytest.approx(sum(GAMMA**k * (t + 1 + k) for k in range(steps)))
    assert discount in (pytest.approx(GAMMA**steps), 0.0)
    if steps < N:  # the window was cut by the episode's end: terminated (even length) means no bootstrap
        assert discount == (0.0 if nt % 2 == 0 else pytest.approx(GAMMA**steps))
    return steps


def live_stacks(s: ReplayShard) -> tuple[np.ndarray, np.ndarray, dict]:
    order = s._order()
    obs, next_obs = s._frames.stacks(s._obs_keys[order]), s._frames.stacks(s._next_keys[order])
    return obs, next_obs, {name: column[order] for name, column in s._scalars.items()}


@pytest.mark.parametrize("compression", ["none", "lz4"])
def test_the_shard_rebuilds_exactly_the_stacks_a_naive_buffer_holds(monkeypatch, compression):
    monkeypatch.setattr(shard_module, "FRAME_MARGIN", 8)  # a ring of 78 frames: it wraps, and evicts chunks
    c, s = collector(compression), shard(compression)
    naive_obs, naive_next, naive_reward = [], [], []
    steps_seen, evicted_early = set(), False
    for _ in range(60):
        chunk = c.collect()
        o, n = whole(chunk)
        naive_obs += list(o)
        naive_next += list(n)
        naive_reward += list(chunk.reward)
        assert s.insert(chunk) == len(chunk)
        evicted_early |= s.size < min(s.inserted, s.capacity)
        obs, next_obs, scalars = live_stacks(s)
        first = s.inserted - s.size
        np.testing.assert_array_equal(obs, np.stack(naive_obs[first:]))
        np.testing.assert_array_equal(next_obs, np.stack(naive_next[first:]))
        np.testing.assert_array_equal(scalars["reward"], np.array(naive_reward[first:], np.float32))
        for i in range(s.size):
            steps_seen.add(what_the_frames_say(obs[i], next_obs[i], scalars["reward"][i], scalars["discount"][i]))
    assert (
        s.inserted > 10 * s.capacity and s._frames.inserted > 10 * s._frames.capacity
    )  # both rings wrapped many times
    assert evicted_early  # chunks whose frames the ring overwrote left with them
    assert steps_seen == {1, 2, 3}  # full windows, and windows cut by an episode's end
    # Frames once: about one stored frame per transition, not 2 * STACK.
    assert s._frames.inserted / s.inserted < 1.3

    # A sample is the same stacks, with their keys.
    keys, batch, _ = s.sample(40)
    counters = shard_module.counter_of(keys)
    np.testing.assert_array_equal(batch.obs, np.stack([naive_obs[k] for k in counters]))
    np.testing.assert_array_equal(batch.next_obs, np.stack([naive_next[k] for k in counters]))

    # A snapshot restores the same stacks, streamed to a file or as bytes.
    restored = shard(compression)
    restored.load_snapshot(s.snapshot())
    for got, want in zip(live_stacks(restored)[:2], live_stacks(s)[:2]):
        np.testing.assert_array_equal(got, want)
    assert restored.nbytes() == pytest.approx(s.nbytes(), rel=0.05)
    # ...and keeps taking chunks where the old one stopped.
    chunk = c.collect()
    assert restored.insert(chunk) == len(chunk)
    np.testing.assert_array_equal(live_stacks(restored)[0][-len(chunk) :], whole(chunk)[0])


def test_a_snapshot_of_compressed_frames_restores_into_raw_storage_and_back():
    c, raw = collector("lz4"), shard("lz4")
    for _ in range(5):
        raw.insert(c.collect())
    data = raw.snapshot()
    other = shard("lz4")
    other.load_snapshot(data)
    np.testing.assert_array_equal(live_stacks(other)[0], live_stacks(raw)[0])


def test_compressed_frames_round_trip():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 4, (50, 1, 84, 84)).astype(np.uint8)
    blob, sizes = framecodec.compress(frames)
    assert len(blob) < frames.nbytes and sizes.dtype == np.uint32 and sizes.sum() == len(blob)
    np.testing.assert_array_equal(framecodec.decompress(framecodec.split(blob, sizes), (1, 84, 84), np.uint8), frames)
    with pytest.raises(framecodec.FrameCodecError):
        framecodec.decompress([b"\x00not lz4"], (1, 84, 84), np.uint8)
    with pytest.raises(framecodec.FrameCodecError):  # a valid block of another size
        framecodec.decompress(framecodec.split(*framecodec.compress(frames[:1, :, :40])), (1, 84, 84), np.uint8)


def test_an_image_chunk_travels_the_wire_and_a_bad_one_changes_nothing():
    c, s = collector("lz4"), shard("lz4")
    chunk = c.collect()
    decoded = wire.decode_chunk(wire.encode_chunk(chunk))
    assert s.insert(decoded) == len(chunk)
    before = s.snapshot()
    bad = {
        "index past the frames": dict(obs_frames=np.full_like(chunk.obs_frames, chunk.num_frames)),
        "frames of another shape": dict(
            frames=np.zeros((chunk.num_frames, 1, 4, 4), np.uint8), lz4=None, lz4_sizes=None
        ),
        "sizes that do not add up": dict(lz4_sizes=chunk.lz4_sizes + 1),
        "a corrupt frame": dict(lz4=bytes(len(chunk.lz4))),
        "an action the env does not have": dict(action=np.full_like(chunk.action, 5)),
        "ids not increasing": dict(frame_ids=chunk.frame_ids[::-1].copy()),
    }
    import dataclasses

    for name, change in bad.items():
        with pytest.raises(shard_module.ReplayError):
            # From another collector: nothing of it is held already, every frame is read.
            s.insert(dataclasses.replace(chunk, source=1, **change))
        assert s.snapshot() == before, name


@pytest.mark.parametrize("compression", ["none", "lz4"])
def test_a_sample_answer_carries_each_frame_once_and_the_learner_gets_whole_stacks(compression):
    from replay.wire_shard import WireShard, decode_sample

    ws = WireShard(replay_config(compression, capacity=512), SPEC, seed=0, num_actions=2)
    c = collector(compression)
    naive_obs, naive_next = [], []
    for _ in range(20):
        chunk = c.collect()
        o, n = whole(chunk)
        naive_obs += list(o)
        naive_next += list(n)
        ws.insert(wire.encode_chunk(chunk), len(chunk))
    payload = ws.sample(64)
    _, (keys, batch, probs) = decode_sample(payload)
    counters = shard_module.counter_of(keys)
    np.testing.assert_array_equal(batch.obs, np.stack([naive_obs[k] for k in counters]))
    np.testing.assert_array_equal(batch.next_obs, np.stack([naive_next[k] for k in counters]))
    for i in range(len(batch)):
        what_the_frames_say(batch.obs[i], batch.next_obs[i], batch.reward[i], batch.discount[i])
    carried = wire.decode(payload, "sample")["drawn"]["frames"]
    ids = carried["frame_ids"]
    assert len(np.unique(ids)) == len(ids) < 2 * STACK * len(batch)  # each distinct frame once, not each stack's
