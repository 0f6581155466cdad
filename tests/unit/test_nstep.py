"""actors/nstep.py against hand-worked episodes; actors/collector.py on CartPole-v1."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from actors.collector import Collector
from actors.nstep import NStepAssembler
from common import wire
from common.batch import COLUMNS, TransitionBatch
from common.config import ActorsConfig, EnvConfig
from common.nets import NetSpec, NumpyQNetwork

# -- helpers ------------------------------------------------------------------


def add1(asm, obs, action, reward, next_obs, q=0.0, nv=0.0, version=0, term=False, trunc=False, active=True):
    """One step of a single-env assembler, then drain(); obs ids are 1-D observations [id]."""
    asm.add(
        obs=np.array([[obs]], np.float32),
        action=np.array([action], np.int64),
        reward=np.array([reward], np.float32),
        terminated=np.array([term]),
        truncated=np.array([trunc]),
        next_obs=np.array([[next_obs]], np.float32),
        q_taken=np.array([q]),
        next_value=np.array([nv]),
        version=version,
        active=np.array([active]),
    )
    return asm.drain()


def rows(emitted) -> list[dict]:
    """Emitted columns as rows sorted by obs id (the order is not part of the contract)."""
    if emitted is None:
        return []
    assert set(emitted) == set(COLUMNS)
    n = len(emitted["action"])
    for name, col in emitted.items():
        assert col.shape[0] == n, name
        assert col.dtype == (COLUMNS[name] or np.float32), name  # obs: this assembler records float32 vectors
    out = [
        {
            "obs": float(emitted["obs"][i].ravel()[0]),
            "action": int(emitted["action"][i]),
            "reward": float(emitted["reward"][i]),
            "next_obs": float(emitted["next_obs"][i].ravel()[0]),
            "discount": float(emitted["discount"][i]),
            "priority": float(emitted["priority"][i]),
            "version": int(emitted["policy_version"][i]),
        }
        for i in range(n)
    ]
    return sorted(out, key=lambda r: r["obs"])


def check(emitted, expected: list[dict]):
    got = rows(emitted)
    assert len(got) == len(expected), (got, expected)
    for g, e in zip(got, sorted(expected, key=lambda r: r["obs"])):
        for key, value in e.items():
            assert g[key] == pytest.approx(value, rel=1e-5, abs=1e-5), (key, g, e)


# -- hand-worked single-env episodes -------------------------------------------
# n = 3, gamma = 0.9, rewards 1, 2, 3, 4 at t = 0..3, obs id = t, next_obs id = t + 1
# q_taken = 0.5, 1.0, 1.5, 2.0 and next_value = 10, 20, 30, 40 at t = 0..3
Q = [0.5, 1.0, 1.5, 2.0]
NV = [10.0, 20.0, 30.0, 40.0]


def _after_first_three_steps() -> NStepAssembler:
    """An assembler (n = 3, gamma = 0.9) that has taken and checked the episode's first three steps."""
    asm = NStepAssembler(num_envs=1, obs_shape=(1,), n=3, gamma=0.9)
    assert add1(asm, 0, action=1, reward=1, next_obs=1, q=Q[0], nv=NV[0], version=7) is None
    assert add1(asm, 1, action=0, reward=2, next_obs=2, q=Q[1], nv=NV[1], version=8) is None
    out = add1(asm, 2, action=1, reward=3, next_obs=3, q=Q[2], nv=NV[2], version=9)
    # full window: R = 1 + 0.9*2 + 0.81*3 = 5.23, discount 0.9^3 = 0.729, next_obs = obs 3
    # priority = |5.23 + 0.729*30 - 0.5| = |5.23 + 21.87 - 0.5| = 26.6
    check(out, [dict(obs=0, action=1, reward=5.23, discount=0.729, next_obs=3, priority=26.6, version=7)])
    return asm


def test_terminated_episode_emits_partial_returns_with_zero_discount():
    asm = _after_first_three_steps()
    check(
        add1(asm, 3, action=0, reward=4, next_obs=4, q=Q[3], nv=NV[3], version=10, term=True),
        [
            # 2 + 0.9*3 + 0.81*4 = 7.94; |7.94 - 1.0| = 6.94
            dict(obs=1, action=0, reward=7.94, discount=0.0, next_obs=4, priority=6.94, version=8),
            # 3 + 0.9*4 = 6.6; |6.6 - 1.5| = 5.1
            dict(obs=2, action=1, reward=6.6, discount=0.0, next_obs=4, priority=5.1, version=9),
            # 4; |4 - 2| = 2
            dict(obs=3, action=0, reward=4.0, discount=0.0, next_obs=4, priority=2.0, version=10),
        ],
    )


def test_truncated_episode_bootstraps_with_gamma_to_the_steps_left():
    asm = _after_first_three_steps()
    check(
        add1(asm, 3, action=0, reward=4, next_obs=4, q=Q[3], nv=NV[3], version=10, trunc=True),
        [
            # 3 steps left: 0.9^3 = 0.729; |7.94 + 0.729*40 - 1.0| = |7.94 + 29.16 - 1| = 36.1
            dict(obs=1, reward=7.94, discount=0.729, next_obs=4, priority=36.1),
            # 2 steps left: 0.81; |6.6 + 32.4 - 1.5| = 37.5
            dict(obs=2, reward=6.6, discount=0.81, next_obs=4, priority=37.5),
            # 1 step left: 0.9; |4 + 36 - 2| = 38
            dict(obs=3, reward=4.0, discount=0.9, next_obs=4, priority=38.0),
        ],
    )


def test_full_windows_then_truncation_n2():
    # n = 2, gamma = 0.5, rewards 1..6 at t = 0..5, truncated at t = 5
    asm = NStepAssembler(num_envs=1, obs_shape=(1,), n=2, gamma=0.5)
    assert add1(asm, 0, 0, 1, next_obs=1) is None
    check(add1(asm, 1, 0, 2, next_obs=2), [dict(obs=0, reward=1 + 0.5 * 2, discount=0.25, next_obs=2)])  # 2.0
    check(add1(asm, 2, 0, 3, next_obs=3), [dict(obs=1, reward=3.5, discount=0.25, next_obs=3)])
    check(add1(asm, 3, 0, 4, next_obs=4), [dict(obs=2, reward=5.0, discount=0.25, next_obs=4)])
    check(add1(asm, 4, 0, 5, next_obs=5), [dict(obs=3, reward=6.5, discount=0.25, next_obs=5)])
    check(
        add1(asm, 5, 0, 6, next_obs=6, trunc=True),
        [
            dict(obs=4, reward=5 + 0.5 * 6, discount=0.25, next_obs=6),  # 8.0, 2 steps left
            dict(obs=5, reward=6.0, discount=0.5, next_obs=6),  # 1 step left
        ],
    )


def test_short_episodes_and_the_next_episode_starts_clean():
    asm = NStepAssembler(num_envs=1, obs_shape=(1,), n=3, gamma=0.9)
    # a one-step episode that terminates
    check(
        add1(asm, 0, 1, 5, next_obs=1, q=2.0, nv=100.0, term=True),
        [dict(obs=0, reward=5.0, discount=0.0, next_obs=1, priority=3.0)],
    )
    # autoreset step: ignored even though its flags say "terminated"
    assert add1(asm, 1, 0, 999, next_obs=10, term=True, active=False) is None
    # a two-step episode that is truncated: 1 + 0.9*2 = 2.8 (0.81), 2 (0.9)
    assert add1(asm, 10, 0, 1, next_obs=11) is None
    check(
        add1(asm, 11, 0, 2, next_obs=12, trunc=True),
        [
            dict(obs=10, reward=2.8, discount=0.81, next_obs=12),
            dict(obs=11, reward=2.0, discount=0.9, next_obs=12),
        ],
    )
    assert add1(asm, 12, 0, 0, next_obs=20, active=False) is None
    # a fresh episode: the first full window holds only its own rewards 1, 1, 1
    assert add1(asm, 20, 0, 1, next_obs=21) is None
    assert add1(asm, 21, 0, 1, next_obs=22) is None
    check(add1(asm, 22, 0, 1, next_obs=23), [dict(obs=20, reward=1 + 0.9 + 0.81, discount=0.729, next_obs=23)])


def test_n_equals_one():
    asm = NStepAssembler(num_envs=1, obs_shape=(1,), n=1, gamma=0.8)
    check(
        add1(asm, 0, 0, 3, next_obs=1, q=1.0, nv=5.0), [dict(obs=0, reward=3.0, discount=0.8, priority=6.0)]
    )  # |3+4-1|
    check(
        add1(asm, 1, 0, 2, next_obs=2, q=1.0, nv=5.0, term=True), [dict(obs=1, reward=2.0, discount=0.0, priority=1.0)]
    )


def test_two_envs_ending_at_different_times_with_autoreset_steps():
    """n = 2, gamma = 0.5; q_taken = 1 and next_value = 4 everywhere, version = 10 + t.

    env 0: t0 r=1; t1 r=2 terminated; t2 autoreset (r=999, flags garbage);
           t3 r=10 (new episode, obs 10); t4 r=20
    env 1: t0 r=100; t1 r=200; t2 r=300 truncated; t3 autoreset (r=-5); t4 r=7 (obs 110)
    """
    asm = NStepAssembler(num_envs=2, obs_shape=(1,), n=2, gamma=0.5)
    steps = [
        # (obs, action, reward, term, trunc, next_obs, active) for env 0 and env 1
        ((0, 0, 1, False, False, 1, True), (100, 1, 100, False, False, 101, True)),
        ((1, 1, 2, True, False, 2, True), (101, 0, 200, False, False, 102, True)),
        ((2, 1, 999, True, True, 10, False), (102, 1, 300, False, True, 103, True)),
        ((10, 1, 10, False, False, 11, True), (103, 0, -5, False, True, 110, False)),
        ((11, 0, 20, False, False, 12, True), (110, 1, 7, False, False, 111, True)),
    ]
    outs = []
    for t, per_env in enumerate(steps):
        cols = list(zip(*per_env))
        asm.add(
            obs=np.array(cols[0], np.float32)[:, None],
            action=np.array(cols[1], np.int64),
            reward=np.array(cols[2], np.float32),
            terminated=np.array(cols[3]),
            truncated=np.array(cols[4]),
            next_obs=np.array(cols[5], np.float32)[:, None],
            q_taken=np.ones(2),
            next_value=np.full(2, 4.0),
            version=10 + t,
            active=np.array(cols[6]),
        )
        outs.append(asm.drain())
    assert outs[0] is None
    # priority = |R + 4*discount - 1|
    check(
        outs[1],
        [
            dict(obs=100, action=1, reward=100 + 0.5 * 200, discount=0.25, next_obs=102, priority=200.0, version=10),
            dict(obs=0, action=0, reward=1 + 0.5 * 2, discount=0.0, next_obs=2, priority=1.0, version=10),
            dict(obs=1, action=1, reward=2.0, discount=0.0, next_obs=2, priority=1.0, version=11),
        ],
    )
    check(
        outs[2],
        [
            dict(obs=101, action=0, reward=200 + 0.5 * 300, discount=0.25, next_obs=103, priority=350.0, version=11),
            dict(obs=102, action=1, reward=300.0, discount=0.5, next_obs=103, priority=301.0, version=12),
        ],
    )
    assert outs[3] is None
    check(
        outs[4], [dict(obs=10, action=1, reward=10 + 0.5 * 20, discount=0.25, next_obs=12, priority=20.0, version=13)]
    )


# -- property test against a brute-force per-episode reference ---------------


@st.composite
def runs(draw):
    num_envs = draw(st.integers(1, 3))
    # n up to 21: the windows are built from binary pieces (1, 2, 4, 8, 16 steps).
    n = draw(st.integers(1, 21))
    gamma = draw(st.sampled_from([0.5, 0.9, 0.99, 1.0]))
    T = draw(st.integers(1, 60))
    outcomes = draw(
        st.lists(
            st.lists(st.sampled_from(["", "", "", "term", "trunc"]), min_size=num_envs, max_size=num_envs),
            min_size=T,
            max_size=T,
        )
    )
    rewards = draw(st.lists(st.lists(st.integers(-3, 5), min_size=num_envs, max_size=num_envs), min_size=T, max_size=T))
    # When drain() is called, and a buffer small enough to fill between calls.
    drains = draw(st.lists(st.booleans(), min_size=T, max_size=T))
    buffer_steps = draw(st.integers(1, 6))
    return num_envs, n, gamma, T, outcomes, rewards, drains, buffer_steps


def _assemble(run) -> tuple[dict, list[dict]]:
    """Feed the run's steps to an NStepAssembler, draining where the run says: (what it emitted, keyed by
    each transition's obs, and the log of every step it was given)."""
    num_envs, n, gamma, T, outcomes, rewards, drains, buffer_steps = run
    rng = np.random.default_rng(0)
    asm = NStepAssembler(num_envs, (1,), n, gamma, buffer_steps=buffer_steps)
    just_reset = np.zeros(num_envs, bool)
    log = []  # per step: dict of arrays
    got = {}
    for t in range(T):
        active = ~just_reset
        term = np.array([o == "term" for o in outcomes[t]])
        trunc = np.array([o == "trunc" for o in outcomes[t]])
        step = dict(
            obs=np.array([[e * 1000 + t] for e in range(num_envs)], np.float32),
            action=rng.integers(0, 3, num_envs),
            reward=np.array(rewards[t], np.float32),
            terminated=term,
            truncated=trunc,
            next_obs=np.array([[e * 1000 + t + 0.5] for e in range(num_envs)], np.float32),
            q_taken=rng.integers(-5, 5, num_envs).astype(np.float64),
            next_value=rng.integers(-5, 5, num_envs).astype(np.float64),
        )
        asm.add(**step, version=t, active=active)
        log.append({**step, "active": active})
        for r in rows(asm.drain() if drains[t] or t == T - 1 else None):
            assert r["obs"] not in got, "a step was emitted twice"
            got[r["obs"]] = r
        just_reset = active & (term | trunc)
    return got, log


def _reference(log: list[dict], num_envs: int, n: int, gamma: float) -> dict:
    """The n-step transitions the log's episodes make, worked out window by window: obs id -> (the step
    it starts at, its return, its discount, the step it is emitted at)."""
    expected = {}
    for e in range(num_envs):
        episode: list[int] = []
        for t, s in enumerate(log):
            if not s["active"][e]:
                continue
            episode.append(t)
            ended = s["terminated"][e] or s["truncated"][e]
            L = len(episode)
            # full windows: the step n-1 after the start, unless the episode ends there
            if not ended and L >= n:
                i0 = episode[L - n]
                R = sum(gamma**j * float(log[episode[L - n + j]]["reward"][e]) for j in range(n))
                expected[e * 1000 + i0] = (i0, R, gamma**n, t)
            if ended:
                # pending: every start whose window did not fill before the end step
                for i in range(max(0, L - n), L):
                    m = L - i
                    R = sum(gamma**j * float(log[episode[i + j]]["reward"][e]) for j in range(m))
                    d = 0.0 if s["terminated"][e] else gamma**m
                    expected[e * 1000 + episode[i]] = (episode[i], R, d, t)
                episode = []
    return expected


@settings(max_examples=300, deadline=None)
@given(runs())
def test_assembler_matches_reference(run):
    num_envs, n, gamma = run[:3]
    got, log = _assemble(run)
    expected = _reference(log, num_envs, n, gamma)
    assert set(got) == set(map(float, expected))
    for obs_id, (t0, R, d, t_emit) in expected.items():
        e = obs_id // 1000
        g = got[float(obs_id)]
        assert g["reward"] == pytest.approx(R, rel=1e-5, abs=1e-4)
        assert g["discount"] == pytest.approx(d, rel=1e-6, abs=1e-7)
        assert g["next_obs"] == e * 1000 + t_emit + 0.5
        assert g["action"] == log[t0]["action"][e]
        assert g["version"] == t0
        prio = abs(R + d * log[t_emit]["next_value"][e] - log[t0]["q_taken"][e])
        assert g["priority"] == pytest.approx(prio, rel=1e-5, abs=1e-4)


# -- Collector on a real CartPole-v1 vector env ---------------------------------

SPEC = NetSpec(input_shape=(4,), num_actions=2, hidden=(16,))
GAMMA, N = 0.9, 3


def _random_arrays(seed: int) -> dict[str, np.ndarray]:
    import torch

    from common.nets.torch_module import QNetwork, weights_of

    torch.manual_seed(seed)
    return weights_of(QNetwork(SPEC))


def _constant_action_arrays(action: int) -> dict[str, np.ndarray]:
    """Weights whose Q is the head bias alone: greedy always picks `action`."""
    arrays = _random_arrays(0)
    arrays["head.weight"] = np.zeros_like(arrays["head.weight"])
    bias = np.zeros(SPEC.num_actions, np.float32)
    bias[action] = 5.0
    arrays["head.bias"] = bias
    return arrays


def _collector(chunk_size=64, greedy=False, seed=0) -> Collector:
    kwargs = dict(num_collectors=1, envs_per_collector=4, n_step=N, gamma=GAMMA, chunk_size=chunk_size)
    if greedy:
        kwargs.update(epsilon_schedule="linear", linear_start=0.0, linear_end=0.0)
    return Collector(EnvConfig(id="CartPole-v1"), ActorsConfig(**kwargs), SPEC, index=0, seed=seed)


def test_collect_without_weights_raises():
    with pytest.raises(RuntimeError):
        _collector().collect()


def test_collect_returns_valid_chunks_on_cartpole():
    arrays = _random_arrays(1)
    net = NumpyQNetwork(SPEC, arrays)
    collector = _collector()
    collector.set_weights(wire.encode_weights(0, arrays))
    allowed = np.array([0.0] + [GAMMA**k for k in range(1, N + 1)], np.float32)
    returns = np.array([sum(GAMMA**j for j in range(k)) for k in range(1, N + 1)], np.float32)  # CartPole pays 1 a step
    discounts = []
    for _ in range(3):
        batch = collector.collect()
        assert isinstance(batch, TransitionBatch)
        assert len(batch) == 64
        batch.validate(obs_shape=(4,))
        assert np.all(np.isin(batch.action, [0, 1]))
        np.testing.assert_array_equal(batch.policy_version, np.zeros(64))
        # discount in {0} U {gamma^k : 1 <= k <= n}
        assert np.all(np.min(np.abs(batch.discount[:, None] - allowed[None, :]), axis=1) < 1e-6)
        # the n-step return of 1-per-step rewards over k steps; a full window has k = n
        assert np.all(np.min(np.abs(batch.reward[:, None] - returns[None, :]), axis=1) < 1e-5)
        full = np.isclose(batch.discount, GAMMA**N)
        np.testing.assert_allclose(batch.reward[full], returns[-1], rtol=1e-6)
        # initial priority = |R + discount * max_a Q(next_obs) - Q(obs, action)| with the same weights
        q = net(batch.obs)[np.arange(64), batch.action]
        expected = np.abs(batch.reward + batch.discount * net(batch.next_obs).max(axis=1) - q)
        np.testing.assert_allclose(batch.priority, expected, rtol=1e-4, atol=1e-4)
        discounts.append(batch.discount)
    discounts = np.concatenate(discounts)
    assert np.any(discounts == 0.0), "CartPole episodes should terminate within ~50 steps of 4 copies"
    assert collector.episodes > 0 and collector.env_steps > 0
    stats = collector.stats()
    assert stats["policy_version"] == 0 and stats["mean_return"] is not None
    # Counters go into summary.json and checkpoints: plain ints, not NumPy scalars.
    assert type(collector.env_steps) is int and type(collector.episodes) is int
    json.dumps([stats, collector.progress()])


def test_newer_weights_apply_at_next_collect_and_older_are_ignored():
    collector = _collector(greedy=True)
    collector.set_weights(wire.encode_weights(3, _constant_action_arrays(1)))
    assert collector.version == -1  # queued, not applied yet
    first = collector.collect()
    assert collector.version == 3
    np.testing.assert_array_equal(first.action, np.ones(64))
    np.testing.assert_array_equal(first.policy_version, np.full(64, 3))

    collector.set_weights(wire.encode_weights(2, _constant_action_arrays(0)))  # older: ignored
    second = collector.collect()
    assert collector.version == 3
    np.testing.assert_array_equal(second.action, np.ones(64))
    np.testing.assert_array_equal(second.policy_version, np.full(64, 3))

    collector.set_weights(wire.encode_weights(5, _constant_action_arrays(0)))
    assert collector.version == 3
    third = collector.collect()
    assert collector.version == 5
    new = third.policy_version == 5
    assert set(np.unique(third.policy_version)) <= {3, 5}
    assert new.sum() >= 64 - 4 * N  # only transitions already pending can be older
    np.testing.assert_array_equal(third.action[new], 0)
    np.testing.assert_array_equal(third.action[~new], 1)
    assert collector.stats()["weight_updates"] == 2


def test_apex_epsilons_are_per_env_copy_across_all_collectors():
    # 2 collectors x 4 copies are 8 Ape-X actors: copy k of collector i is actor 4i + k,
    # eps = 0.4^(1 + 7 * actor / 7) = 0.4^(1 + actor).
    config = ActorsConfig(num_collectors=2, envs_per_collector=4)
    eps = [Collector(EnvConfig(id="CartPole-v1"), config, SPEC, index=i, seed=0).epsilon for i in range(2)]
    np.testing.assert_allclose(np.concatenate(eps), [0.4 ** (1 + a) for a in range(8)], rtol=1e-12)


def test_per_copy_epsilons_explore_at_their_own_rates():
    from actors.policy import epsilon_greedy

    q = np.tile([[0.0, 1.0]], (20_000, 1))  # greedy is action 1 everywhere
    eps = np.where(np.arange(20_000) % 2 == 0, 0.0, 0.5)
    action = epsilon_greedy(q, eps, np.random.default_rng(0))
    assert np.all(action[eps == 0.0] == 1)
    # eps 0.5 over 2 actions: action 0 with probability 0.25 (10,000 draws: sd 0.004)
    assert abs(np.mean(action[eps == 0.5] == 0) - 0.25) < 0.02


def test_weights_arriving_mid_chunk_apply_within_a_few_steps():
    from actors.collector import WEIGHTS_CHECK_STEPS

    steps = 4 * WEIGHTS_CHECK_STEPS  # vector steps of 4 copies in one chunk
    collector = _collector(chunk_size=4 * steps, greedy=True)
    collector.set_weights(wire.encode_weights(3, _constant_action_arrays(1)))
    step, taken = collector._step, []

    def step_and_deliver():
        taken.append(collector.version)
        if len(taken) == 10:  # arrives from the actor's other thread, mid-chunk
            collector.set_weights(wire.encode_weights(5, _constant_action_arrays(0)))
        step()

    collector._step = step_and_deliver
    chunk = collector.collect()
    # Applied at the first check after it arrived, not at the next chunk.
    assert taken[:10] == [3] * 10
    assert set(taken[WEIGHTS_CHECK_STEPS:]) == {5}
    np.testing.assert_array_equal(chunk.action[chunk.policy_version == 5], 0)
    np.testing.assert_array_equal(chunk.action[chunk.policy_version == 3], 1)


def test_block_explorer_explores_each_copy_at_its_own_rate():
    from actors.policy import BlockExplorer

    rng = np.random.default_rng(0)
    explore = BlockExplorer(num_envs=4, num_actions=3, rng=rng, block=7)  # blocks end mid-run
    greedy = np.array([2, 2, 0, 1])
    eps = np.array([0.0, 0.3, 0.6, 1.0])
    actions = np.array([explore(greedy, eps) for _ in range(20_000)])
    assert np.all(actions[:, 0] == 2)
    # A uniform action over 3 is the greedy one a third of the time: P(not greedy) = eps * 2/3.
    off_greedy = (actions != greedy).mean(axis=0)
    np.testing.assert_allclose(off_greedy[1:], eps[1:] * 2 / 3, atol=0.015)  # 20,000 draws: sd <= 0.0035
    # Uniform among the actions when exploring: copy 3 always explores.
    np.testing.assert_allclose(np.bincount(actions[:, 3], minlength=3) / 20_000, [1 / 3] * 3, atol=0.015)


def test_block_explorer_redraw_follows_the_rng_state():
    from actors.policy import BlockExplorer

    a = BlockExplorer(2, 2, np.random.default_rng(5), block=16)
    greedy = np.zeros(2, dtype=np.int64)
    for _ in range(3):
        a(greedy, 0.5)
    state = a.rng.bit_generator.state
    expected = [a(greedy, 0.5) for _ in range(40)][16 - 3 :]  # the draws of the next blocks
    b = BlockExplorer(2, 2, np.random.default_rng(99), block=16)
    b(greedy, 0.5)
    b.rng.bit_generator.state = state
    b.redraw()
    np.testing.assert_array_equal(np.array([b(greedy, 0.5) for _ in range(27)]), np.array(expected))
