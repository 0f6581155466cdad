"""replay/: ReplayShard, the rate limiter, cross-shard sampling and LocalReplay."""

from __future__ import annotations

import dataclasses
import io
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import wire
from common.batch import TransitionBatch
from common.config import ReplayConfig
from replay.client import LocalReplay
from replay.limiter import RateLimiter
from replay.sampling import importance_weights, pick_shard, split_minibatches
from replay.shard import ReplayError, ReplayShard, counter_of
from replay.snapshot import PART_KIND, SNAPSHOT_KIND

OBS_SHAPE = (4,)


def make_batch(n: int, start: int = 0, priority=None, marker: float = 0.0) -> TransitionBatch:
    """n items whose obs[:, 0] is the item's id (start + i), obs[:, 1] a marker."""
    ids = np.arange(start, start + n)
    obs = np.zeros((n, *OBS_SHAPE), dtype=np.float32)
    obs[:, 0] = ids
    obs[:, 1] = marker
    if priority is None:
        priority = np.ones(n)
    return TransitionBatch(
        obs=obs,
        action=(ids % 2).astype(np.int64),
        reward=ids.astype(np.float32),
        next_obs=obs + np.float32(0.5),
        discount=np.full(n, 0.99, dtype=np.float32),
        priority=np.asarray(priority, dtype=np.float32).reshape(n),
        policy_version=ids.astype(np.int64),
    )


def config(**overrides) -> ReplayConfig:
    base = dict(
        num_shards=1,
        capacity=100,
        prioritized=True,
        alpha=0.6,
        beta=0.4,
        priority_eps=1e-3,
        min_size=1,
        samples_per_insert=0.0,
        rate_tolerance=1000,
    )
    base.update(overrides)
    return ReplayConfig(**base)


def weight(p, cfg: ReplayConfig):
    return (np.asarray(p, np.float64) + cfg.priority_eps) ** cfg.alpha


def snapshot_docs(data: bytes) -> list[tuple[str, dict]]:
    """A snapshot's documents: its header, then its columns' parts."""
    return list(wire.read_documents(io.BytesIO(data), (SNAPSHOT_KIND, PART_KIND)))


def snapshot_bytes(docs: list[tuple[str, dict]]) -> bytes:
    return b"".join(wire.encode(kind, body) for kind, body in docs)


def snapshot_columns(data: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    (_, header), *parts = snapshot_docs(data)
    columns: dict[str, list] = {}
    for _, part in parts:
        columns.setdefault(part["name"], []).append(part["data"])
    return header, {name: np.concatenate(pieces) for name, pieces in columns.items()}


def stored_ids(shard: ReplayShard) -> np.ndarray:
    """Ids of the stored items, oldest first, read from a snapshot (public API)."""
    return snapshot_columns(shard.snapshot())[1]["obs"][:, 0].astype(np.int64)


def state(shard: ReplayShard):
    return shard.stats(), shard.snapshot()


def draw_many(shard: ReplayShard, calls: int, n: int):
    """The insert counters (the keys without their epoch) and probabilities of many draws."""
    keys, probs = [], []
    for _ in range(calls):
        k, batch, p = shard.sample(n)
        # the data travels with its keys: item k has id k in these tests
        np.testing.assert_array_equal(batch.obs[:, 0].astype(np.int64), counter_of(k))
        np.testing.assert_array_equal(k, shard.key_of(counter_of(k)))  # every key carries the shard's epoch
        keys.append(counter_of(k))
        probs.append(p)
    return np.concatenate(keys), np.concatenate(probs)


def assert_frequencies(keys: np.ndarray, expected: dict[int, float]):
    n = len(keys)
    assert set(np.unique(keys)) <= set(expected), "sampled a key that is not stored"
    for key, p in expected.items():
        freq = np.count_nonzero(keys == key) / n
        se = math.sqrt(p * (1 - p) / n)
        assert abs(freq - p) <= 4 * se + 1e-12, (key, freq, p)


# -- construction -----------------------------------------------------------


def test_capacity_and_min_size_are_split_across_shards():
    shard = ReplayShard(config(num_shards=4, capacity=100, min_size=10), OBS_SHAPE, seed=0)
    assert shard.capacity == 25
    assert shard.min_size == 3  # ceil(10 / 4)
    shard.insert(make_batch(2))
    assert not shard.ready()
    assert shard.sample(1) is None
    shard.insert(make_batch(1, start=2))
    assert shard.ready()
    assert shard.sample(1) is not None


# -- FIFO eviction and keys -------------------------------------------------


@pytest.mark.parametrize("prioritized", [True, False])
def test_fifo_eviction_keys_are_global_insert_counters(prioritized):
    shard = ReplayShard(config(capacity=8, prioritized=prioritized), OBS_SHAPE, seed=1)
    assert shard.insert(make_batch(5, start=0)) == 5
    assert shard.insert(make_batch(6, start=5)) == 6
    assert shard.size == 8 and shard.inserted == 11
    np.testing.assert_array_equal(stored_ids(shard), np.arange(3, 11))  # 0, 1, 2 evicted
    keys, _ = draw_many(shard, 20, 16)  # checks ids == keys for every draw
    assert keys.min() >= 3 and keys.max() <= 10


@settings(max_examples=60, deadline=None)
@given(capacity=st.integers(1, 12), sizes=st.lists(st.integers(0, 30), min_size=1, max_size=8))
def test_ring_holds_the_newest_items_like_a_reference_list(capacity, sizes):
    """Chunks of any size, wrapping the ring anywhere (or more than filling it):
    the stored items, their order and the sum-tree's mass are the newest
    `capacity` items of a plain list of everything inserted."""
    cfg = config(capacity=capacity)
    shard = ReplayShard(cfg, OBS_SHAPE, seed=4)
    reference: list[tuple[int, float]] = []  # (id, priority) of every item, oldest first
    start = 0
    for n in sizes:
        priority = (np.arange(n) % 5) * 0.5
        shard.insert(make_batch(n, start=start, priority=priority))
        reference += list(zip(range(start, start + n), priority))
        start += n
    kept = reference[-capacity:]
    ids = np.array([i for i, _ in kept], dtype=np.int64)
    _, columns = snapshot_columns(shard.snapshot())  # oldest item first
    if not ids.size:
        assert "obs" not in columns or len(columns["obs"]) == 0
        return
    np.testing.assert_array_equal(columns["obs"][:, 0].astype(np.int64), ids)
    # every column, not just obs, landed in the item's slot (make_batch derives them all from the id)
    np.testing.assert_array_equal(columns["action"], ids % 2)
    np.testing.assert_array_equal(columns["reward"], ids.astype(np.float32))
    np.testing.assert_array_equal(columns["next_obs"][:, 0], ids.astype(np.float32) + np.float32(0.5))
    np.testing.assert_array_equal(columns["policy_version"], ids)
    # and each item's sum-tree leaf is its own priority's weight
    np.testing.assert_allclose(columns["tree"], weight([p for _, p in kept], cfg), rtol=1e-6)
    assert shard.stats()["mass"] == pytest.approx(float(weight([p for _, p in kept], cfg).sum()), rel=1e-9)


def test_single_batch_larger_than_capacity_keeps_the_newest():
    shard = ReplayShard(config(capacity=8), OBS_SHAPE, seed=2)
    shard.insert(make_batch(3, start=0))
    shard.insert(make_batch(20, start=3))
    assert shard.inserted == 23 and shard.size == 8
    np.testing.assert_array_equal(stored_ids(shard), np.arange(15, 23))
    keys, _ = draw_many(shard, 10, 16)
    assert keys.min() >= 15 and keys.max() <= 22


@pytest.mark.parametrize("prioritized", [True, False])
def test_an_empty_batch_stores_nothing_and_changes_nothing(prioritized):
    shard = ReplayShard(config(capacity=8, prioritized=prioritized), OBS_SHAPE, seed=3)
    shard.insert(make_batch(5, start=0))
    before = state(shard)
    assert shard.insert(make_batch(0)) == 0
    assert state(shard) == before


# -- sampling frequencies ---------------------------------------------------


def test_prioritized_sampling_follows_priorities_to_the_alpha():
    cfg = config(capacity=10, alpha=0.6, priority_eps=1e-3)
    shard = ReplayShard(cfg, OBS_SHAPE, seed=3)
    priorities = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 0.5])
    shard.insert(make_batch(6, priority=priorities))
    w = weight(priorities, cfg)
    expected = w / w.sum()
    assert shard.mass() == pytest.approx(w.sum(), rel=1e-6)
    keys, probs = draw_many(shard, 100, 200)
    # the reported draw probability is the item's share of the mass
    np.testing.assert_allclose(probs, expected[keys], rtol=1e-6)
    assert_frequencies(keys, dict(enumerate(expected)))


def test_uniform_sampling_covers_only_stored_items():
    shard = ReplayShard(config(capacity=10, prioritized=False), OBS_SHAPE, seed=4)
    shard.insert(make_batch(14))  # keys 4..13 stay
    assert shard.mass() == 10.0
    keys, probs = draw_many(shard, 50, 200)
    np.testing.assert_array_equal(probs, np.full(len(keys), 0.1))
    assert_frequencies(keys, {k: 0.1 for k in range(4, 14)})


def test_sample_slices_are_shuffled_not_in_slot_order():
    """Stratified draws are shuffled: the first half of a draw is not just low slots."""
    shard = ReplayShard(config(capacity=64), OBS_SHAPE, seed=5)
    shard.insert(make_batch(64))
    keys, _, _ = shard.sample(64)
    assert not np.all(np.diff(keys) >= 0)


# -- priorities -------------------------------------------------------------


def test_update_priorities_changes_sampling_frequencies():
    cfg = config(capacity=4, alpha=1.0, priority_eps=1e-3)
    shard = ReplayShard(cfg, OBS_SHAPE, seed=6)
    shard.insert(make_batch(4, priority=np.ones(4)))
    assert shard.update_priorities(shard.key_of([2]), np.array([29.0])) == 1
    w = weight([1.0, 1.0, 29.0, 1.0], cfg)
    assert shard.mass() == pytest.approx(w.sum(), rel=1e-9)
    keys, probs = draw_many(shard, 60, 100)
    np.testing.assert_allclose(probs, (w / w.sum())[keys], rtol=1e-9)
    assert_frequencies(keys, dict(enumerate(w / w.sum())))


def test_update_priorities_skips_stale_and_future_keys():
    cfg = config(capacity=4, alpha=1.0)
    shard = ReplayShard(cfg, OBS_SHAPE, seed=7)
    shard.insert(make_batch(4, priority=np.full(4, 2.0)))
    shard.insert(make_batch(2, start=4, priority=np.array([3.0, 5.0])))  # keys 4, 5 overwrite 0, 1
    updated = shard.update_priorities(shard.key_of([0, 1, 2, 3, 6, 99]), np.full(6, 50.0))
    assert updated == 2  # only keys 2 and 3 are still stored
    expected_mass = weight([3.0, 5.0, 50.0, 50.0], cfg).sum()
    assert shard.mass() == pytest.approx(expected_mass, rel=1e-9)
    keys, probs = draw_many(shard, 40, 100)
    w = dict(zip([4, 5, 2, 3], weight([3.0, 5.0, 50.0, 50.0], cfg) / expected_mass))
    np.testing.assert_allclose(probs, [w[k] for k in keys], rtol=1e-9)


def test_update_priorities_by_sampled_keys_round_trip():
    cfg = config(capacity=16, alpha=1.0)
    shard = ReplayShard(cfg, OBS_SHAPE, seed=8)
    shard.insert(make_batch(16, priority=np.ones(16)))
    keys, _, _ = shard.sample(8)
    new = counter_of(keys).astype(np.float64) + 1.0  # priority key+1 for the sampled items
    shard.update_priorities(keys, new)
    final = np.ones(16)
    for k, p in zip(counter_of(keys), new):  # sequential semantics: last write per key wins
        final[k] = p
    assert shard.mass() == pytest.approx(weight(final, cfg).sum(), rel=1e-9)


# -- rate limiter -----------------------------------------------------------


def test_rate_limiter_through_the_shard():
    """Each request is counted before it is checked: the deficit after an
    insert stays <= +tolerance, after a sample >= -tolerance."""
    cfg = config(capacity=1000, prioritized=False, min_size=10, samples_per_insert=1.0, rate_tolerance=20)
    shard = ReplayShard(cfg, OBS_SHAPE, seed=9)
    assert shard.sample(1) is None  # below min_size: sampling waits
    assert shard.insert(make_batch(10)) == 10  # warm-up fill is free (deficit stays 0)
    assert shard.insert(make_batch(30, start=10)) == 0  # 0 + 30 > 20: it would overshoot the window
    assert shard.insert(make_batch(20, start=10)) == 20  # 0 + 20 <= 20: deficit 20
    before = shard.size
    assert shard.insert(make_batch(1, start=30)) == 0  # 21 > 20: collectors wait
    assert shard.size == before and shard.stats()["refused_inserts"] == 2
    assert shard.sample(10) is not None  # 20 - 10 = 10 >= -20; deficit 10
    assert shard.insert(make_batch(10, start=30)) == 10  # 10 + 10 <= 20; deficit 20
    assert shard.insert(make_batch(1, start=40)) == 0  # 21 > 20
    assert shard.sample(40) is not None  # 20 - 40 = -20 >= -20; deficit -20
    assert shard.sample(1) is None  # -21 < -20: the learner waits
    assert shard.stats()["refused_samples"] == 2
    assert shard.insert(make_batch(5, start=40)) == 5  # deficit -15
    assert shard.sample(6) is None  # -21
    assert shard.sample(5) is not None  # -20


def test_rate_limiter_counts_only_items_beyond_min_size():
    cfg = config(capacity=1000, prioritized=False, min_size=10, samples_per_insert=2.0, rate_tolerance=10)
    shard = ReplayShard(cfg, OBS_SHAPE, seed=10)
    assert shard.insert(make_batch(15)) == 15  # 5 items beyond min_size count: deficit 10
    assert shard.insert(make_batch(1, start=15)) == 0  # 10 + 2 > 10


def test_the_fill_below_min_size_is_never_refused():
    """Below min_size nobody can sample, so a refused insert would wait for ever
    (a first chunk whose items beyond min_size are worth more than the window)."""
    cfg = config(capacity=1000, prioritized=False, min_size=10, samples_per_insert=4.0, rate_tolerance=10)
    shard = ReplayShard(cfg, OBS_SHAPE, seed=10)
    assert shard.insert(make_batch(40)) == 40  # 30 beyond min_size x 4 = 120 > 10, but no one could sample yet
    assert shard.insert(make_batch(1, start=40)) == 0  # from here the window holds
    assert shard.sample(10) is not None


def test_rate_limiter_zero_disables_the_limit():
    cfg = config(capacity=50, prioritized=False, min_size=5, samples_per_insert=0.0, rate_tolerance=1)
    shard = ReplayShard(cfg, OBS_SHAPE, seed=11)
    for i in range(20):
        assert shard.insert(make_batch(10, start=10 * i)) == 10
    for _ in range(20):
        assert shard.sample(50) is not None


@settings(max_examples=100, deadline=None)
@given(
    spi=st.sampled_from([0.5, 1.0, 2.0, 4.0, 8.0]),
    request=st.integers(1, 16),
    chunk=st.integers(1, 16),
    extra=st.integers(0, 20),
    ops=st.lists(st.tuples(st.booleans(), st.integers(1, 16)), max_size=80),
)
def test_limiter_never_blocks_both_sides_and_never_overshoots(spi, request, chunk, extra, ops):
    """With the smallest window the config allows (2 * tolerance >= chunk * spi
    + request), an insert of a chunk or a sample request is always allowed;
    and no granted request ever takes the deficit out of [-tol, +tol]."""
    tol = math.ceil((chunk * spi + request) / 2) + extra
    lim = RateLimiter(spi, tol, min_size=5)
    size = 5
    for is_insert, k in ops:
        assert lim.can_insert(chunk, size) or lim.can_sample(request, size)
        if is_insert and lim.can_insert(min(k, chunk), size):
            lim.record_insert(min(k, chunk), size)
            size += min(k, chunk)
        elif not is_insert and lim.can_sample(min(k, request), size):
            lim.record_sample(min(k, request))
        assert -tol <= lim.deficit <= tol


def test_the_config_refuses_a_window_that_could_block_both_sides():
    from common.config import ConfigError, load

    with pytest.raises(ConfigError, match="replay.rate_tolerance: must be at least"):
        load(None, ["actors.chunk_size=8192", "replay.samples_per_insert=2", "replay.rate_tolerance=9000"])
    load(
        None, ["actors.chunk_size=8192", "replay.samples_per_insert=2", "replay.rate_tolerance=9216"]
    )  # (16384 + 2048) / 2


# -- bad input leaves the shard unchanged -----------------------------------


def _bad_batches():
    good = make_batch(3, start=100)
    n = 3
    nan_reward = good.reward.copy()
    nan_reward[1] = np.nan
    neg_prio = good.priority.copy()
    neg_prio[0] = -0.1
    return {
        "obs shape": dataclasses.replace(good, obs=np.zeros((n, 3), np.float32), next_obs=np.zeros((n, 3), np.float32)),
        "next_obs shape": dataclasses.replace(good, next_obs=np.zeros((n, 5), np.float32)),
        "obs dtype": dataclasses.replace(
            good, obs=good.obs.astype(np.float64), next_obs=good.next_obs.astype(np.float64)
        ),
        "action dtype": dataclasses.replace(good, action=good.action.astype(np.int32)),
        "length mismatch": dataclasses.replace(good, reward=good.reward[:2]),
        "nan reward": dataclasses.replace(good, reward=nan_reward),
        "negative priority": dataclasses.replace(good, priority=neg_prio),
        "inf obs": dataclasses.replace(good, obs=np.full((n, 4), np.inf, np.float32)),
        "discount > 1": dataclasses.replace(good, discount=np.full(n, 1.5, np.float32)),
        "not an array": dataclasses.replace(good, action=[0, 1, 0]),
    }


@pytest.mark.parametrize("prioritized", [True, False])
@pytest.mark.parametrize("name", list(_bad_batches()))
def test_bad_insert_raises_and_leaves_shard_unchanged(name, prioritized):
    shard = ReplayShard(config(capacity=8, prioritized=prioritized), OBS_SHAPE, seed=12)
    shard.insert(make_batch(10))
    before = state(shard)
    with pytest.raises(ReplayError):
        shard.insert(_bad_batches()[name])
    assert state(shard) == before


@pytest.mark.parametrize(
    "keys, priorities",
    [
        (np.array([0, 1]), np.array([1.0])),  # length mismatch
        (np.array([[0, 1]]), np.array([[1.0, 1.0]])),  # not 1-D
        (np.array([0.0, 1.0]), np.array([1.0, 1.0])),  # float keys
        (np.array([0, 1], np.uint8), np.array([1.0, 1.0])),  # not int64 (uint8 arithmetic overflows)
        (np.array([0, 1]), np.array([1e30, 1.0])),  # beyond any real TD error
        (np.array([0, 1]), np.array([1.0, -1.0])),  # negative priority
        (np.array([0, 1]), np.array([1.0, np.nan])),  # NaN
        (np.array([0, 1]), np.array([np.inf, 1.0])),  # inf
    ],
)
def test_bad_priority_update_raises_and_leaves_shard_unchanged(keys, priorities):
    shard = ReplayShard(config(capacity=8), OBS_SHAPE, seed=13)
    shard.insert(make_batch(8))
    before = state(shard)
    with pytest.raises(ReplayError):
        shard.update_priorities(keys, priorities)
    assert state(shard) == before


def test_sample_size_must_be_positive():
    shard = ReplayShard(config(capacity=8), OBS_SHAPE, seed=14)
    shard.insert(make_batch(8))
    with pytest.raises(ReplayError):
        shard.sample(0)


# -- snapshots --------------------------------------------------------------


def _filled(prioritized: bool, seed: int = 15) -> ReplayShard:
    cfg = config(capacity=8, prioritized=prioritized)
    shard = ReplayShard(cfg, OBS_SHAPE, seed=seed)
    shard.insert(make_batch(5, priority=np.arange(5) + 1.0))
    shard.insert(make_batch(6, start=5, priority=np.arange(6) * 0.5))  # wraps around
    if prioritized:
        shard.update_priorities(shard.key_of([4, 9]), np.array([7.0, 0.25]))
    shard.sample(3)
    return shard


@pytest.mark.parametrize("prioritized", [True, False])
def test_snapshot_round_trip_restores_contents_exactly(prioritized):
    src = _filled(prioritized)
    data = src.snapshot()
    dst = ReplayShard(config(capacity=8, prioritized=prioritized), OBS_SHAPE, seed=99)
    dst.insert(make_batch(2, start=500))  # something to replace
    dst.load_snapshot(data)
    assert dst.snapshot() == data
    for key in ("size", "capacity", "inserted", "sampled", "mass", "ready"):
        assert dst.stats()[key] == src.stats()[key], key
    # counters survive (item k is still counter k, the next insert gets 11),
    # but under a new epoch: keys handed out before the restore name nothing
    keys, _ = draw_many(dst, 10, 8)
    assert keys.min() >= 3 and keys.max() <= 10
    assert dst.epoch != src.epoch
    if prioritized:
        assert dst.update_priorities(src.key_of([3, 10]), np.array([1.0, 1.0])) == 0
        assert dst.update_priorities(dst.key_of([3, 10]), np.array([1.0, 1.0])) == 2
        assert src.update_priorities(src.key_of([3, 10]), np.array([1.0, 1.0])) == 2
        assert dst.mass() == pytest.approx(src.mass(), rel=1e-12)
    dst.insert(make_batch(1, start=11))
    assert stored_ids(dst)[-1] == 11 and dst.inserted == 12


def test_keys_of_an_earlier_shard_process_never_name_a_new_item():
    """A learner that sampled from a shard before it was killed must not
    re-prioritise the items its restarted process stores under the same counters."""
    cfg = config(capacity=8, alpha=1.0)
    before = ReplayShard(cfg, OBS_SHAPE, seed=3)
    before.insert(make_batch(8))
    old_keys, _, _ = before.sample(4)
    after = ReplayShard(cfg, OBS_SHAPE, seed=3)  # the same constructor arguments, as a restart has
    after.insert(make_batch(8, start=100))
    mass = after.mass()
    assert after.update_priorities(old_keys, np.full(4, 1000.0)) == 0
    assert after.mass() == mass


def test_restored_limiter_does_not_block_inserts():
    cfg = config(capacity=100, prioritized=False, min_size=5, samples_per_insert=1.0, rate_tolerance=5)
    src = ReplayShard(cfg, OBS_SHAPE, seed=16)
    src.insert(make_batch(5))
    src.insert(make_batch(5, start=5))  # deficit 5: the next insert is refused
    assert src.insert(make_batch(1, start=10)) == 0
    # a shard whose own limiter is blocking inserts, restored from src
    dst = ReplayShard(cfg, OBS_SHAPE, seed=17)
    dst.insert(make_batch(5))
    dst.insert(make_batch(5, start=5))
    assert dst.insert(make_batch(1, start=25)) == 0
    dst.load_snapshot(src.snapshot())
    assert dst.insert(make_batch(1, start=25)) == 1


def _corruptions(data: bytes):
    (_, header), *parts = snapshot_docs(data)
    size = header["inserted"] - header["oldest"]

    def with_(**changes):
        return snapshot_bytes([(SNAPSHOT_KIND, {**header, **changes}), *parts])

    def with_column(name, value):
        kept = [(k, p) for k, p in parts if p["name"] != name]
        return snapshot_bytes(
            [
                (SNAPSHOT_KIND, header),
                *kept,
                *([(PART_KIND, {"name": name, "data": value})] if value is not None else []),
            ]
        )

    return {
        "empty": b"",
        "first byte": data[:1],
        "half": data[: len(data) // 2],
        "all but one byte": data[:-1],
        "header only": snapshot_bytes([(SNAPSHOT_KIND, header)]),
        "wrong kind": snapshot_bytes([("batch", header), *parts]),
        "wrong version": wire.encode(SNAPSHOT_KIND, header, version=wire.VERSION + 1) + snapshot_bytes(parts),
        "two headers": snapshot_bytes([(SNAPSHOT_KIND, header), (SNAPSHOT_KIND, header), *parts]),
        "wrong capacity": with_(capacity=16),
        "wrong obs_shape": with_(obs_shape=[5]),
        "inserted disagrees with size": with_(inserted=5),
        "missing column": with_column("reward", None),
        "column wrong dtype": with_column("reward", np.zeros(size, np.float64)),
        "column with NaN": with_column("reward", np.full(size, np.nan, np.float32)),
        "column too short": with_column("reward", np.zeros(size - 1, np.float32)),
        "tree wrong length": with_column("tree", np.ones(size + 1)),
        "tree negative": with_column("tree", -np.ones(size)),
        "tree missing": with_column("tree", None),
        "inserted not an int": with_(inserted="11"),
        "an action the env does not have": with_column("action", np.full(size, 7, np.int64)),
    }


@pytest.mark.parametrize("name", list(_corruptions(_filled(True).snapshot())))
def test_corrupted_snapshot_raises_wire_error_and_changes_nothing(name):
    bad = _corruptions(_filled(True).snapshot())[name]
    dst = ReplayShard(config(capacity=8), OBS_SHAPE, seed=18, num_actions=2)
    dst.insert(make_batch(3, start=200, priority=np.array([1.0, 2.0, 3.0])))
    before = state(dst)
    with pytest.raises(wire.WireError):
        dst.load_snapshot(bad)
    assert state(dst) == before


@pytest.mark.parametrize("item_shape", [(1,), (3,), (2, 2)])
def test_snapshot_with_wrong_obs_item_shape_is_rejected(item_shape):
    """A snapshot whose obs columns do not have the shard's item shape is corrupt.

    The envelope claims obs_shape [4] (this shard's), but the columns hold
    items of another shape: load_snapshot must refuse it with WireError and
    leave the shard as it was (not broadcast the data into the ring, nor fail
    halfway with another error).
    """
    src = _filled(True)
    (_, header), *parts = snapshot_docs(src.snapshot())
    size = header["inserted"] - header["oldest"]
    odd = np.ones((size, *item_shape), np.float32)
    parts = [(k, {**p, "data": odd} if p["name"] in ("obs", "next_obs") else p) for k, p in parts]
    bad = snapshot_bytes([(SNAPSHOT_KIND, header), *parts])
    dst = ReplayShard(config(capacity=8), OBS_SHAPE, seed=19)
    dst.insert(make_batch(3, start=200))
    before = state(dst)
    with pytest.raises(wire.WireError):
        dst.load_snapshot(bad)
    assert state(dst) == before


@settings(max_examples=50, deadline=None)
@given(st.data())
def test_mutated_snapshot_either_loads_or_raises_wire_error(data):
    src_bytes = bytearray(_filled(True).snapshot())
    for _ in range(data.draw(st.integers(1, 4))):
        pos = data.draw(st.integers(0, len(src_bytes) - 1))
        src_bytes[pos] ^= 1 << data.draw(st.integers(0, 7))
    if data.draw(st.booleans()):
        src_bytes = src_bytes[: data.draw(st.integers(0, len(src_bytes)))]
    dst = ReplayShard(config(capacity=8), OBS_SHAPE, seed=20)
    dst.insert(make_batch(3, start=200))
    before = state(dst)
    try:
        dst.load_snapshot(bytes(src_bytes))
    except wire.WireError:
        assert state(dst) == before


def test_save_and_restore(tmp_path):
    src = _filled(True)
    path = tmp_path / "shard0.snap"
    src.save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["shard0.snap"]  # no temp file left behind
    dst = ReplayShard(config(capacity=8), OBS_SHAPE, seed=21)
    dst.restore(path)
    assert dst.snapshot() == src.snapshot()
    # saving again replaces the file
    src.insert(make_batch(1, start=11))
    src.save(path)
    dst.restore(path)
    assert dst.inserted == 12


def test_restore_errors_raise_replay_error_and_change_nothing(tmp_path):
    dst = ReplayShard(config(capacity=8), OBS_SHAPE, seed=22)
    dst.insert(make_batch(4))
    before = state(dst)
    with pytest.raises(ReplayError):
        dst.restore(tmp_path / "missing.snap")
    garbage = tmp_path / "garbage.snap"
    garbage.write_bytes(b"\x00not a snapshot at all")
    with pytest.raises(ReplayError):
        dst.restore(garbage)
    truncated = tmp_path / "truncated.snap"
    truncated.write_bytes(_filled(True).snapshot()[:-10])
    with pytest.raises(ReplayError):
        dst.restore(truncated)
    assert state(dst) == before


# -- replay/sampling.py -----------------------------------------------------


def test_pick_shard_frequencies_proportional_to_mass_among_ready():
    masses = np.array([1.0, 2.0, 3.0, 4.0])
    ready = np.array([True, False, True, True])
    rng = np.random.default_rng(23)
    n = 20000
    picks = np.array([pick_shard(masses, ready, rng) for _ in range(n)])
    # the non-ready shard is probed with the mean ready mass (8/3)
    w = np.array([1.0, 8.0 / 3.0, 3.0, 4.0])
    assert_frequencies(picks, dict(enumerate(w / w.sum())))
    # conditional on a ready shard, exactly proportional to the masses 1 : 3 : 4
    ready_picks = picks[picks != 1]
    assert_frequencies(ready_picks, {0: 1 / 8, 2: 3 / 8, 3: 4 / 8})


def test_pick_shard_with_none_ready_probes_uniformly():
    rng = np.random.default_rng(24)
    picks = np.array([pick_shard(np.array([0.0, 0.0, 5.0]), np.zeros(3, bool), rng) for _ in range(6000)])
    assert_frequencies(picks, {0: 1 / 3, 1: 1 / 3, 2: 1 / 3})


def test_importance_weights_by_hand():
    w = importance_weights(np.array([0.1, 0.2, 0.4]), beta=0.5)
    # (1/p)^beta / max = (p_min / p)^beta = [1, sqrt(1/2), sqrt(1/4)]
    np.testing.assert_allclose(w, [1.0, math.sqrt(0.5), 0.5], rtol=1e-6)
    assert w.dtype == np.float32
    np.testing.assert_allclose(importance_weights(np.array([0.05, 0.5]), beta=1.0), [1.0, 0.1], rtol=1e-6)
    np.testing.assert_array_equal(importance_weights(np.array([0.3, 0.01]), beta=0.0), [1.0, 1.0])


def test_split_minibatches():
    assert split_minibatches(10, 4) == [slice(0, 4), slice(4, 8)]
    assert split_minibatches(8, 4) == [slice(0, 4), slice(4, 8)]
    assert split_minibatches(3, 4) == []


# -- replay/client.py LocalReplay -------------------------------------------


def test_local_replay_minibatches_carry_shard_index_and_weights():
    cfg = config(num_shards=2, capacity=40, alpha=0.7, beta=0.5, min_size=2)
    shards = [ReplayShard(cfg, OBS_SHAPE, seed=30 + j) for j in range(2)]
    replay = LocalReplay(shards, batch_size=5, batches_per_call=3, beta=cfg.beta, seed=31)
    prios = {0: np.arange(10) + 1.0, 1: (np.arange(10) + 1.0) ** 2}
    # round robin: the first insert goes to shard 0, the second to shard 1
    assert replay.insert(make_batch(10, priority=prios[0], marker=0.0))
    assert replay.insert(make_batch(10, priority=prios[1], marker=1.0))
    assert [s.size for s in shards] == [10, 10] and replay.size() == 20
    seen = set()
    for _ in range(60):
        sampled = replay.sample()
        assert sampled is not None
        j = sampled.shard
        seen.add(j)
        assert len(sampled.keys) == 5 and len(sampled.batch) == 5
        np.testing.assert_array_equal(sampled.batch.obs[:, 1], np.full(5, float(j)))  # came from shard j
        counters = counter_of(sampled.keys)
        np.testing.assert_array_equal(sampled.batch.obs[:, 0].astype(np.int64), counters)
        w = weight(prios[j], cfg)
        p = w[counters] / w.sum()
        expected = p ** (-cfg.beta)
        expected /= expected.max()
        np.testing.assert_allclose(sampled.weights, expected, rtol=1e-5)
    assert seen == {0, 1}


def test_local_replay_update_priorities_goes_to_the_sampled_shard():
    cfg = config(num_shards=2, capacity=40, alpha=1.0, min_size=2)
    shards = [ReplayShard(cfg, OBS_SHAPE, seed=40 + j) for j in range(2)]
    replay = LocalReplay(shards, batch_size=4, batches_per_call=1, beta=0.4, seed=41)
    replay.insert(make_batch(10))
    replay.insert(make_batch(10))
    masses = [s.mass() for s in shards]
    sampled = replay.sample()
    replay.update_priorities(sampled, np.full(4, 100.0))
    j = sampled.shard
    assert shards[1 - j].mass() == masses[1 - j]
    final = np.ones(10)
    final[counter_of(sampled.keys)] = 100.0
    assert shards[j].mass() == pytest.approx(weight(final, cfg).sum(), rel=1e-9)


def test_local_replay_waits_until_a_shard_is_ready():
    cfg = config(num_shards=2, capacity=40, min_size=20)  # 10 per shard
    shards = [ReplayShard(cfg, OBS_SHAPE, seed=50 + j) for j in range(2)]
    replay = LocalReplay(shards, batch_size=4, batches_per_call=1, beta=0.4, seed=51)
    replay.insert(make_batch(9))
    replay.insert(make_batch(9))
    assert all(replay.sample() is None for _ in range(10))
