"""replay/sumtree.py: SumTree against a brute-force list of leaf priorities."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from replay.sumtree import SumTree

SETTINGS = settings(max_examples=80, deadline=None)


@st.composite
def tree_histories(draw):
    """A capacity and a list of set() calls, each a list of (index, value) pairs.

    Values are small integers (often 0) so every prefix sum is exact in float64
    and the tree can be compared with the reference bit for bit.
    """
    capacity = draw(st.integers(1, 40))
    calls = draw(
        st.lists(
            st.lists(
                st.tuples(st.integers(0, capacity - 1), st.sampled_from([0, 0, 1, 2, 3, 5, 8, 13, 100])),
                min_size=0,
                max_size=2 * capacity + 3,  # long enough to repeat indices within a call
            ),
            min_size=1,
            max_size=6,
        )
    )
    return capacity, calls


def build(capacity, calls):
    tree = SumTree(capacity)
    ref = np.zeros(capacity, dtype=np.float64)
    for call in calls:
        idx = np.array([i for i, _ in call], dtype=np.int64)
        val = np.array([v for _, v in call], dtype=np.float64)
        tree.set(idx, val)
        for i, v in call:  # plain sequential writes: the last value for an index wins
            ref[i] = v
    return tree, ref


def reference_find(ref: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """The leaf i with cumsum[i-1] <= t < cumsum[i] (never a zero leaf)."""
    return np.searchsorted(np.cumsum(ref), targets, side="right")


@SETTINGS
@given(tree_histories())
def test_total_and_get_match_reference(history):
    capacity, calls = history
    tree, ref = build(capacity, calls)
    assert tree.total == ref.sum()
    np.testing.assert_array_equal(tree.get(np.arange(capacity)), ref)
    # get on a scalar and on an arbitrary (repeated) index array
    idx = np.array([capacity - 1, 0, capacity - 1])
    np.testing.assert_array_equal(tree.get(idx), ref[idx])


@SETTINGS
@given(tree_histories(), st.lists(st.floats(0.0, 1.0, exclude_max=True), min_size=1, max_size=30))
def test_find_matches_prefix_sum_search(history, fractions):
    capacity, calls = history
    tree, ref = build(capacity, calls)
    total = ref.sum()
    if total == 0:
        return
    cums = np.cumsum(ref)
    # random targets plus every exact boundary below the total (the hard cases)
    boundaries = np.unique(np.concatenate(([0.0], cums[cums < total])))
    targets = np.concatenate((np.array(fractions) * total, boundaries))
    found = tree.find(targets)
    expected = reference_find(ref, targets)
    np.testing.assert_array_equal(found, expected)
    assert np.all(ref[found] > 0), "find() returned a zero-priority leaf"


@SETTINGS
@given(tree_histories(), st.integers(1, 64), st.integers(0, 2**32 - 1))
def test_sample_never_returns_zero_priority_leaves(history, n, seed):
    capacity, calls = history
    tree, ref = build(capacity, calls)
    rng = np.random.default_rng(seed)
    if ref.sum() == 0:
        with pytest.raises(ValueError):
            tree.sample(n, rng)
        return
    drawn = tree.sample(n, rng)
    assert drawn.shape == (n,)
    assert np.all((drawn >= 0) & (drawn < capacity))
    assert np.all(ref[drawn] > 0)


@SETTINGS
@given(st.integers(1, 50), st.lists(st.just(0.0) | st.floats(1e-6, 1e6), min_size=1, max_size=50), st.integers(0, 1000))
def test_find_with_non_integer_priorities_lands_in_the_right_band(capacity, values, seed):
    """With rounding in play, the leaf found must still contain the target (up to rounding)."""
    values = np.array(values[:capacity] + [0.0] * max(0, capacity - len(values)))[:capacity]
    rng = np.random.default_rng(seed)
    values[rng.random(capacity) < 0.3] = 0.0  # plenty of zero leaves
    tree = SumTree(capacity)
    tree.set(np.arange(capacity), values)
    total = values.sum()
    np.testing.assert_allclose(tree.total, total, rtol=1e-12)
    if tree.total <= 0:
        return
    # random targets plus the largest one sample() uses: just below the total
    top = np.nextafter(tree.total, 0)
    targets = np.append(np.minimum(rng.random(40) * tree.total, top), top)
    found = tree.find(targets)
    assert np.all(values[found] > 0)
    cums = np.cumsum(values)
    lo = np.where(found > 0, cums[np.maximum(found - 1, 0)], 0.0)
    hi = cums[found]
    tol = 1e-9 * total
    assert np.all(targets >= lo - tol) and np.all(targets < hi + tol)


def test_rounding_near_the_total_never_reaches_an_empty_subtree():
    """With these priorities, the running target at the largest draw rounds past
    the left sum into a subtree whose mass is 0; find must not step into it."""
    values = np.array(
        [
            41.52060049102202,
            18.368540788418215,
            30.420353378944213,
            18.43879064470957,
            0.0,
            45.94308742064518,
            71.64007406828159,
            0.0,
            0.0,
        ]
    )
    tree = SumTree(len(values))
    tree.set(np.arange(len(values)), values)
    top = np.nextafter(tree.total, 0)
    assert values[tree.find(np.array([top]))[0]] > 0
    drawn = tree.sample(1000, np.random.default_rng(0))
    assert np.all(values[drawn] > 0)


def test_repeated_index_in_one_call_last_value_wins():
    tree = SumTree(5)
    tree.set(np.array([2, 4, 2, 2, 4]), np.array([1.0, 7.0, 9.0, 3.0, 0.0]))
    np.testing.assert_array_equal(tree.get(np.arange(5)), [0, 0, 3.0, 0, 0])
    assert tree.total == 3.0


def test_scalar_value_broadcasts():
    tree = SumTree(6)
    tree.set(np.array([0, 3, 5]), 2.5)
    np.testing.assert_array_equal(tree.get(np.arange(6)), [2.5, 0, 0, 2.5, 0, 2.5])
    assert tree.total == 7.5


def test_capacity_one():
    tree = SumTree(1)
    tree.set(np.array([0]), np.array([4.0]))
    assert tree.total == 4.0
    np.testing.assert_array_equal(tree.find(np.array([0.0, 3.999])), [0, 0])
    np.testing.assert_array_equal(tree.sample(5, np.random.default_rng(0)), np.zeros(5))


@pytest.mark.parametrize(
    "index, value, error",
    [
        ([5], [1.0], IndexError),
        ([-1], [1.0], IndexError),
        ([1], [-0.5], ValueError),
        ([1], [np.nan], ValueError),
        ([1], [np.inf], ValueError),
        ([0, 1], [1.0, -1.0], ValueError),
    ],
)
def test_invalid_set_raises_and_changes_nothing(index, value, error):
    tree = SumTree(5)
    tree.set(np.arange(5), np.array([1.0, 2.0, 3.0, 4.0, 5.0]))
    with pytest.raises(error):
        tree.set(np.array(index), np.array(value))
    np.testing.assert_array_equal(tree.get(np.arange(5)), [1, 2, 3, 4, 5])
    assert tree.total == 15.0


def test_capacity_must_be_positive():
    with pytest.raises(ValueError):
        SumTree(0)


def test_sampling_frequencies_match_priorities():
    priorities = np.array([0.0, 1.0, 5.0, 0.0, 2.0, 8.0, 3.0, 0.0, 1.0, 4.0, 0.5])  # capacity 11: not a power of two
    tree = SumTree(len(priorities))
    tree.set(np.arange(len(priorities)), priorities)
    rng = np.random.default_rng(12345)
    draws = np.concatenate([tree.sample(997, rng) for _ in range(60)])
    counts = np.bincount(draws, minlength=len(priorities))
    n = len(draws)
    p = priorities / priorities.sum()
    # Binomial standard errors; stratified sampling only reduces the variance.
    se = np.sqrt(p * (1 - p) / n)
    freq = counts / n
    assert np.all(counts[priorities == 0] == 0)
    assert np.all(np.abs(freq - p) <= 4 * se + 1e-12), (freq, p)


@settings(max_examples=80, deadline=None)
@given(
    capacity=st.integers(1, 70),
    writes=st.lists(st.tuples(st.integers(0, 69), st.lists(st.floats(0, 100), min_size=0, max_size=70)), max_size=8),
)
def test_set_range_equals_set_and_a_brute_force_sum(capacity, writes):
    ranged, pointwise = SumTree(capacity), SumTree(capacity)
    reference = np.zeros(capacity)
    for start, values in writes:
        start = start % capacity
        values = np.array(values[: capacity - start])
        ranged.set_range(start, values)
        pointwise.set(np.arange(start, start + len(values)), values)
        reference[start : start + len(values)] = values
    np.testing.assert_allclose(ranged.get(np.arange(capacity)), reference)
    assert ranged.total == pytest.approx(reference.sum(), rel=1e-9, abs=1e-9)
    assert ranged._tree.tolist() == pytest.approx(pointwise._tree.tolist(), rel=1e-12, abs=1e-12)


def test_set_range_refuses_out_of_bounds_and_bad_values():
    tree = SumTree(8)
    with pytest.raises(IndexError):
        tree.set_range(6, np.ones(3))
    with pytest.raises(ValueError):
        tree.set_range(0, np.array([1.0, np.nan]))
    assert tree.total == 0.0
