"""common/schedules.py: Ape-X per-actor epsilons and linear decay."""

from __future__ import annotations

import pytest

from common.schedules import apex_epsilon, linear_decay


@pytest.mark.parametrize(
    "index, expected",
    [
        (0, 0.4),  # 0.4 ** 1
        (1, 0.16),  # 0.4 ** 2
        (2, 0.064),  # 0.4 ** 3
        (7, 0.00065536),  # 0.4 ** 8
    ],
)
def test_apex_epsilon_hand_values_n8(index, expected):
    assert apex_epsilon(index, 8) == pytest.approx(expected, rel=1e-12)


def test_apex_epsilon_hand_values_n3():
    # 0.4 ** (1 + 7 * i / 2): i = 1 -> 0.4 ** 4.5
    assert apex_epsilon(0, 3) == pytest.approx(0.4)
    assert apex_epsilon(1, 3) == pytest.approx(0.4**4.5)
    assert apex_epsilon(2, 3) == pytest.approx(0.4**8)


def test_apex_epsilon_custom_base_and_alpha():
    # 0.5 ** (1 + 3 * 1 / 1) = 0.0625
    assert apex_epsilon(1, 2, base=0.5, alpha=3.0) == pytest.approx(0.0625)
    assert apex_epsilon(0, 2, base=0.5, alpha=3.0) == pytest.approx(0.5)


@pytest.mark.parametrize("count", [2, 5, 8, 64])
def test_apex_epsilon_monotone_decreasing(count):
    values = [apex_epsilon(i, count) for i in range(count)]
    assert all(a > b for a, b in zip(values, values[1:]))
    assert values[0] == pytest.approx(0.4) and values[-1] == pytest.approx(0.4**8)


def test_apex_epsilon_single_actor_gets_base():
    assert apex_epsilon(0, 1) == 0.4
    assert apex_epsilon(0, 1, base=0.25) == 0.25


@pytest.mark.parametrize("index, count", [(-1, 4), (4, 4), (1, 1)])
def test_apex_epsilon_rejects_out_of_range_index(index, count):
    with pytest.raises(ValueError):
        apex_epsilon(index, count)


def test_linear_decay_endpoints_midpoint_and_clamping():
    assert linear_decay(0, 1.0, 0.02, 100) == pytest.approx(1.0)
    assert linear_decay(100, 1.0, 0.02, 100) == pytest.approx(0.02)
    assert linear_decay(50, 1.0, 0.02, 100) == pytest.approx(0.51)  # (1.0 + 0.02) / 2
    assert linear_decay(25, 1.0, 0.0, 100) == pytest.approx(0.75)
    assert linear_decay(1000, 1.0, 0.02, 100) == pytest.approx(0.02)  # constant afterwards
    assert linear_decay(-5, 1.0, 0.02, 100) == pytest.approx(1.0)  # never above start
