"""A solve is confirmed: a screening evaluation at the target is followed by
fresh episodes of the same version, and only they solve the run; the best
policy is kept on disk (actors/evaluator.py, deploy/job/monitor.py, deploy/rundir/best_policy.py)."""

import numpy as np
import pytest

from actors.evaluator import CONFIRM_SEED_OFFSET, Evaluator, rank
from common import wire
from common.config import Config, EnvConfig, RunConfig
from common.nets import NetSpec
from deploy.job.monitor import RunMonitor
from deploy.rundir import best_policy

ENV = "tests.unit.seeded_envs:SeededReturn-v0"
SPEC = NetSpec(input_shape=(4,), num_actions=2, hidden=(8,))
SEED = 5


def payload(version: int) -> bytes:
    rng = np.random.default_rng(version)
    return wire.encode_weights(version, {k: rng.normal(size=s).astype(np.float32) for k, s in SPEC.shapes().items()})


def evaluator(pass_below: int, confirm_episodes: int = 7) -> Evaluator:
    e = Evaluator(
        EnvConfig(id=ENV, kwargs={"pass_below": pass_below}),
        SPEC,
        episodes=3,
        epsilon=0.0,
        seed=SEED,
        target_return=10.0,
        confirm_episodes=confirm_episodes,
    )
    e.set_weights(payload(3))
    return e


def test_a_screening_at_the_target_is_confirmed_on_fresh_seeds_of_the_same_version():
    r = evaluator(pass_below=10**9).evaluate()
    assert r["mean_return"] == 10.0 and r["seed"] == SEED and r["episodes"] == 3
    c = r["confirmation"]
    assert c["episodes"] == 7 and c["policy_version"] == r["policy_version"] == 3
    assert c["seed"] == SEED + CONFIRM_SEED_OFFSET  # seeds SEED+1e6 .. +6: none a screening one used
    assert c["mean_return"] == 10.0 and r["solved"] is True
    assert r["time"] >= c["time"] - 1e-9 and r["weights"] == payload(3)


def test_a_lucky_screening_whose_confirmation_falls_short_does_not_solve():
    e = evaluator(pass_below=100)  # the screening seeds (5-7) score 10, the confirmation's (1,000,005-) 0
    r = e.evaluate()
    assert r["mean_return"] == 10.0 and r["confirmation"]["mean_return"] == 0.0
    assert r["solved"] is False
    # The next confirmation plays other fresh seeds again.
    e.set_weights(payload(4))
    assert e.evaluate()["confirmation"]["seed"] == SEED + CONFIRM_SEED_OFFSET + 7


def test_below_the_target_no_confirmation_runs_and_with_none_asked_the_screening_decides():
    assert "confirmation" not in evaluator(pass_below=0).evaluate()
    r = evaluator(pass_below=10**9, confirm_episodes=0).evaluate()
    assert "confirmation" not in r and r["solved"] is True


def test_only_a_result_better_than_every_earlier_one_carries_weights():
    e = evaluator(pass_below=100)
    first = e.evaluate()  # unconfirmed, screening 10
    e.set_weights(payload(4))
    second = e.evaluate()  # the same rank: nothing new to keep
    assert "weights" in first and "weights" not in second
    assert rank({"mean_return": 1.0, "solved": True, "confirmation": {"mean_return": 1.0}}) > rank(first)


def monitor(tmp_path, confirm: int = 100) -> RunMonitor:
    config = Config(env=EnvConfig(id=ENV), run=RunConfig(target_return=10.0, confirm_episodes=confirm))
    return RunMonitor(config, tmp_path, start_time=1000.0)


def result(version: int, screening: float, confirmation: float | None, started: float, end: float) -> dict:
    r = {
        "policy_version": version,
        "mean_return": screening,
        "min_return": screening,
        "episodes": 20,
        "seed": 1,
        "started": started,
        "time": end,
        "weights": payload(version),
    }
    if confirmation is not None:
        r["confirmation"] = {
            "policy_version": version,
            "mean_return": confirmation,
            "min_return": 0.0,
            "episodes": 100,
            "seed": 1_000_001,
            "time": end,
        }
    r["solved"] = confirmation is not None and confirmation >= 10.0
    return r


def test_the_monitor_solves_at_the_end_of_the_first_passed_confirmation_and_keeps_that_policy(tmp_path):
    m = monitor(tmp_path)
    m.on_eval(result(10, 6.0, None, 1002.0, 1002.5))
    assert best_policy.read_record(tmp_path)["policy_version"] == 10  # the best so far, not confirmed
    m.on_eval(result(20, 11.0, 8.0, 1004.0, 1005.0))  # lucky screening
    assert m.solved_at is None
    m.on_eval(result(30, 10.5, 10.2, 1006.0, 1007.5))
    assert m.solved_at["time_s"] == pytest.approx(7.5)  # the confirmation's end, from the command's start
    m.on_eval(result(40, 12.0, None, 1008.0, 1008.5))  # scores higher, but unconfirmed: not kept
    record, online = best_policy.read(tmp_path)
    assert record["policy_version"] == 30 and record["confirmed"] is True
    assert record["confirmation"]["mean_return"] == 10.2 and record["confirmation"]["seed"] == 1_000_001
    assert set(online) == set(SPEC.shapes())
    s = m.summary()
    assert s["solved"] and s["final_eval_return"] == 10.2
    assert s["solve"]["screening"]["mean_return"] == 10.5 and s["solve"]["confirmation"]["episodes"] == 100
    assert [c["solved"] for c in s["confirmations"]] == [False, True]
    assert s["best_policy"]["policy_version"] == 30


def test_a_resumed_monitor_does_not_replace_a_better_best_policy(tmp_path):
    monitor(tmp_path).on_eval(result(30, 10.5, 10.2, 1006.0, 1007.5))
    resumed = monitor(tmp_path)
    resumed.on_eval(result(50, 7.0, None, 1002.0, 1002.5))
    assert best_policy.read_record(tmp_path)["policy_version"] == 30


def test_a_corrupt_best_policy_file_is_refused_naming_it(tmp_path):
    (tmp_path / best_policy.FILE).write_bytes(b"\x93garbage")
    with pytest.raises(best_policy.BestPolicyError, match=best_policy.FILE):
        best_policy.read(tmp_path)


def test_after_a_confirmed_version_only_a_better_screening_is_confirmed():
    e = Evaluator(
        EnvConfig(id=ENV, kwargs={"pass_below": 10**9}),
        SPEC,
        episodes=3,
        epsilon=0.0,
        seed=SEED,
        target_return=5.0,
        confirm_episodes=7,
    )
    e.set_weights(payload(3))
    assert e.evaluate()["solved"] is True  # confirmed at 10
    e.set_weights(payload(4))
    again = e.evaluate()  # screens 10 again: cannot beat the confirmed 10, so 7 more episodes are not spent on it
    assert "confirmation" not in again and again["solved"] is False and e.confirmations == 1
