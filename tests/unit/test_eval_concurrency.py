"""Evaluations that play at once (run.eval_concurrency) and confirmations
played beside their screening (run.early_confirmation), for envs whose steps
wait: the versions, seeds and weights each result carries stay its own
(actors/evaluator.py). Overlap is shown by a barrier the env's resets meet at,
which evaluations played one after another break."""

import threading
import time

import numpy as np
import pytest

from actors.evaluator import CONFIRM_SEED_OFFSET, Evaluator
from common import wire
from common.config import EnvConfig
from common.envs import env_seed
from common.nets import NetSpec
from tests.unit import seeded_envs

ENV = "tests.unit.seeded_envs:MeetingReturn-v0"
SPEC = NetSpec(input_shape=(4,), num_actions=2, hidden=(8,))
SEED, SCREEN, CONFIRM = 5, 3, 7
MEET_S = 2.0  # a barrier nobody else reaches breaks after this


def payload(version: int) -> bytes:
    rng = np.random.default_rng(version)
    return wire.encode_weights(version, {k: rng.normal(size=s).astype(np.float32) for k, s in SPEC.shapes().items()})


def meet(seeds: list[int]) -> None:
    """The first copies reset with these seeds wait for each other."""
    seeded_envs.MEETINGS.clear()
    barrier = threading.Barrier(len(seeds), timeout=MEET_S)
    seeded_envs.MEETINGS.update({s: barrier for s in seeds})


def evaluator(pass_below: int, episodes: int = SCREEN, **kw) -> Evaluator:
    return Evaluator(
        EnvConfig(id=ENV, kwargs={"pass_below": pass_below}),
        SPEC,
        episodes=episodes,
        epsilon=0.0,
        seed=SEED,
        target_return=10.0,
        confirm_episodes=CONFIRM,
        **kw,
    )


def until(condition, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


def run_three_versions(e: Evaluator) -> tuple[threading.Thread, list[BaseException]]:
    """run() in a thread, handed versions 1, 2 and 3 one after another (each once the one before began)."""
    errors: list[BaseException] = []

    def loop():
        try:
            e.run()
        except BaseException as error:  # what WatchedThread would report
            errors.append(error)

    thread = threading.Thread(target=loop)
    thread.start()
    for version in (1, 2, 3):
        e.set_weights(payload(version))
        until(lambda v=version: e.evaluations >= v or bool(errors))
    return thread, errors


@pytest.fixture(autouse=True)
def no_meetings_left():
    yield
    seeded_envs.MEETINGS.clear()


def test_three_evaluations_play_at_once_each_with_its_own_version_and_weights():
    # One copy a screening (consecutive screenings' copies share seeds): each waits for the other two.
    meet([env_seed(SEED + i) for i in range(3)])
    e = evaluator(pass_below=0, episodes=1, concurrency=3)  # below the target: nothing to confirm
    thread, errors = run_three_versions(e)
    until(lambda: len(e._results) == 3 or bool(errors))
    e.stop()
    thread.join(5)
    assert not errors
    results = sorted(e.results(), key=lambda r: r["policy_version"])
    assert [r["policy_version"] for r in results] == [1, 2, 3]
    assert sorted(r["seed"] for r in results) == [env_seed(SEED + i) for i in range(3)]
    # Only a result better than every earlier one carries weights, and they are its own version's.
    for r in results:
        assert r.get("weights") in (None, payload(r["policy_version"]))
    assert sum("weights" in r for r in results) >= 1


def test_one_at_a_time_the_same_three_break_the_barrier_and_run_raises():
    meet([env_seed(SEED + i) for i in range(3)])
    e = evaluator(pass_below=0, episodes=1, concurrency=1)
    thread, errors = run_three_versions(e)
    thread.join(MEET_S + 5)
    assert len(errors) == 1 and isinstance(errors[0], threading.BrokenBarrierError)


@pytest.mark.parametrize("early", [True, False])
def test_an_early_confirmation_plays_beside_its_screening_and_decides(early):
    meet([env_seed(SEED), env_seed(SEED + CONFIRM_SEED_OFFSET)])  # the screening's first copy meets the confirmation's
    e = evaluator(pass_below=10**9, early_confirmation=early)
    e.set_weights(payload(3))
    if not early:  # played after its screening, the confirmation finds nobody at the barrier
        with pytest.raises(threading.BrokenBarrierError):
            e.evaluate()
        return
    r = e.evaluate()
    c = r["confirmation"]
    assert c["seed"] == SEED + CONFIRM_SEED_OFFSET and c["episodes"] == CONFIRM and c["policy_version"] == 3
    assert r["solved"] is True and r["time"] >= c["time"] - 1e-9
    assert e.env_steps == SCREEN + CONFIRM


def test_an_early_confirmation_of_a_screening_below_the_target_is_dropped_and_its_seeds_not_played_again():
    e = evaluator(pass_below=100, early_confirmation=True)  # screening seeds score 10 only below 100
    e.set_weights(payload(3))
    assert e.evaluate()["solved"] is False  # passes its screening, its confirmation (seeds 1,000,005-) scores 0
    e2 = evaluator(pass_below=0, early_confirmation=True)
    e2.set_weights(payload(3))
    r = e2.evaluate()  # below the target: the confirmation played beside it is not reported
    assert "confirmation" not in r and r["solved"] is False and e2.env_steps == SCREEN + CONFIRM
    assert e2.confirmations == 1  # the dropped one's seeds are counted: a next confirmation plays fresh ones


def test_an_evaluator_stopped_once_still_confirms_early_when_asked_again():
    e = evaluator(pass_below=10**9, early_confirmation=True)
    e.stop()  # the end of one run() (a collector's loop stopped and started again keeps its evaluator)
    e.set_weights(payload(3))
    r = e.evaluate()
    assert r["solved"] is True and r["confirmation"]["episodes"] == CONFIRM
