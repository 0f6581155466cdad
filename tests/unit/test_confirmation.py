"""A solve is confirmed: a screening evaluation at the target is followed by
fresh episodes of the same version, and only they solve the run; the best
policy is kept on disk (actors/evaluator.py, deploy/job/monitor.py, deploy/rundir/best_policy.py)."""

import numpy as np
import pytest

from actors.evaluator import CONFIRM_SEED_OFFSET, Evaluator, rank
from common import wire
from common.config import Config, ConfigError, EnvConfig, RunConfig, from_dict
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


# ---------------------------------------------------------------- run.confirm_best


def best_keeping_evaluator(confirm_best: bool, pass_below: int = 100) -> Evaluator:
    """Screening seeds (5-7; below pass_below) score 10 whatever is played, fresh ones 0, or 5 for action 1; the
    target (20) is out of reach."""
    return Evaluator(
        EnvConfig(id=ENV, kwargs={"pass_below": pass_below, "action_reward": 5.0}),
        SPEC,
        episodes=3,
        epsilon=0.0,
        seed=SEED,
        target_return=20.0,
        confirm_episodes=7,
        confirm_best=confirm_best,
    )


def kept_version(e: Evaluator, versions: dict[int, int]) -> int:
    """Evaluate each version (its greedy action) in turn; the last one whose result carried weights."""
    kept = None
    for version, action in versions.items():
        e.set_weights(lane_policy(version, action))
        if "weights" in e.evaluate():
            kept = version
    assert kept is not None
    return kept


def test_with_confirm_best_the_kept_policy_is_the_one_that_scores_on_fresh_episodes_not_the_luckiest_screening():
    # Both versions screen 10 (lucky seeds); on fresh episodes version 3 scores 0 and version 4 scores 5.
    assert kept_version(best_keeping_evaluator(confirm_best=False), {3: 0, 4: 1}) == 3  # the first lucky screening
    e = best_keeping_evaluator(confirm_best=True)
    assert kept_version(e, {3: 0, 4: 1}) == 4
    assert e.confirmations == 2


def test_with_confirm_best_a_screening_below_the_kept_score_is_not_confirmed_and_none_solves_below_the_target():
    e = best_keeping_evaluator(confirm_best=True)
    e.set_weights(lane_policy(3, 1))
    first = e.evaluate()
    assert first["confirmation"]["mean_return"] == 5.0 and first["solved"] is False and "weights" in first
    e.set_weights(lane_policy(4, 1))
    assert "confirmation" in e.evaluate()  # screens 10 > the kept 5: confirmed, at 5 again (not kept: no better)
    e = best_keeping_evaluator(confirm_best=True, pass_below=0)  # every seed scores 5 for action 1
    e.set_weights(lane_policy(3, 1))
    assert e.evaluate()["confirmation"]["mean_return"] == 5.0
    e.set_weights(lane_policy(4, 1))
    again = e.evaluate()  # screens 5, the kept score: 7 more episodes could not beat it
    assert "confirmation" not in again and "weights" not in again and e.confirmations == 1


def test_confirm_best_without_confirmations_is_refused_naming_the_key():
    with pytest.raises(ConfigError, match=r"run\.confirm_best: needs confirmations"):
        from_dict({"env": {"id": "CartPole-v1"}, "run": {"confirm_best": True, "confirm_episodes": 0}})


# ---------------------------------------------------------------- judged at run.eval_epsilon

LANES = "tests.unit.lane_env:Lanes-v0"  # always-0 scores 10 greedy, about -1.3 at 0.3; always-1: 5 and 2.9


def lane_policy(version: int, action: int) -> bytes:
    """Weights whose greedy action is `action` on every observation (Q is the head's bias alone)."""
    arrays = {k: np.zeros(s, np.float32) for k, s in SPEC.shapes().items()}
    arrays["head.bias"][action] = 1.0
    return wire.encode_weights(version, arrays)


def lanes_evaluator(epsilon: float) -> Evaluator:
    return Evaluator(
        EnvConfig(id=LANES),
        SPEC,
        episodes=60,
        epsilon=epsilon,
        seed=SEED,
        target_return=1.0,
        confirm_episodes=200,
    )


def test_the_confirmation_plays_at_eval_epsilon_and_reports_the_greedy_score_beside():
    e = lanes_evaluator(0.3)
    e.set_weights(lane_policy(4, action=1))
    r = e.evaluate()
    c = r["confirmation"]
    assert r["epsilon"] == c["epsilon"] == 0.3 and "greedy_mean_return" not in r  # a screening plays at 0.3 only
    assert 1.0 <= c["mean_return"] < 4.5 and r["solved"] is True  # the epsilon episodes decide, below greedy's 5
    assert c["greedy_mean_return"] == c["greedy_min_return"] == 5.0 and c["greedy_eval_s"] > 0
    # Both plays were 200 episodes on the confirmation's own seeds: 200 x 10 greedy steps beside the others.
    assert c["episodes"] == 200 and c["seed"] == SEED + CONFIRM_SEED_OFFSET
    assert e.env_steps >= r["episodes"] + 200 + 200 * 10


def test_at_epsilon_0_the_episodes_are_the_greedy_ones_and_none_are_played_twice():
    e = lanes_evaluator(0.0)
    e.set_weights(lane_policy(4, action=1))
    r = e.evaluate()
    c = r["confirmation"]
    assert r["greedy_mean_return"] == r["mean_return"] == 5.0
    assert c["greedy_mean_return"] == c["mean_return"] == 5.0 and "greedy_eval_s" not in c
    assert e.env_steps == (60 + 200) * 10


@pytest.mark.parametrize("epsilon, kept", [(0.3, 4), (0.0, 3)])
def test_the_measure_decides_the_solve_and_the_kept_policy(tmp_path, epsilon, kept):
    """Version 3 always plays 0 (greedy 10, about -1.3 at 0.3), version 4 always 1 (greedy 5, about 2.9):
    judged at 0.3 the second solves and is kept, though its greedy score is half; judged greedily the first."""
    e = lanes_evaluator(epsilon)
    config = Config(
        env=EnvConfig(id=LANES), run=RunConfig(target_return=1.0, confirm_episodes=200, eval_epsilon=epsilon)
    )
    m = RunMonitor(config, tmp_path, start_time=1000.0)
    results = []
    for version, action in ((3, 0), (4, 1)):
        e.set_weights(lane_policy(version, action))
        results.append(e.evaluate())
        m.on_eval(results[-1])
    first, second = results
    if epsilon > 0:
        assert first["mean_return"] < 1.0 and "confirmation" not in first and not first["solved"]
        assert second["solved"] and "weights" in second
    else:
        assert first["solved"] and first["confirmation"]["mean_return"] == 10.0
        assert "confirmation" not in second and "weights" not in second  # 5 cannot beat the confirmed 10
    record, _ = best_policy.read(tmp_path)
    assert record["policy_version"] == kept and record["confirmed"] is True and record["epsilon"] == epsilon
    s = m.summary()
    assert s["eval_epsilon"] == epsilon and s["solve"]["epsilon"] == epsilon
    assert s["solve"]["confirmation"]["policy_version"] == kept
    greedy = {3: 10.0, 4: 5.0}[kept]
    assert s["solve"]["greedy_return"] == s["final_greedy_return"] == greedy
    assert s["best_policy"]["greedy_return"] == record["confirmation"]["greedy_mean_return"] == greedy
    assert s["best_policy"]["eval_return"] == s["final_eval_return"] == record["confirmation"]["mean_return"]
    assert s["confirmations"][0]["confirm_greedy_return"] == greedy and s["confirmations"][0]["epsilon"] == epsilon
    m.metrics.close()


def test_a_failed_confirmation_ranks_by_its_own_mean_not_the_lucky_screening():
    lucky = {"mean_return": 12.0, "solved": False, "confirmation": {"mean_return": 3.0}}
    plain = {"mean_return": 5.0, "solved": False}
    assert rank(plain) > rank(lucky)


def test_a_best_policy_file_without_an_epsilon_reads_as_measured_at_the_runs(tmp_path):
    """One written before records carried their epsilon: the run's evaluator played it at run.eval_epsilon."""
    arrays = wire.decode_weights(payload(30))[1]
    old = {"policy_version": 30, "confirmed": True, "screening": {"mean_return": 10.5}, "confirmation": None}
    (tmp_path / best_policy.FILE).write_bytes(wire.encode(best_policy.KIND, {**old, "online": arrays}))
    assert best_policy.read_record(tmp_path)["epsilon"] is None
    config = Config(env=EnvConfig(id=ENV), run=RunConfig(target_return=10.0, eval_epsilon=0.05))
    m = RunMonitor(config, tmp_path, start_time=1000.0)
    assert m.best_policy["epsilon"] == 0.05
    m.on_eval({**result(50, 7.0, None, 1002.0, 1002.5), "epsilon": 0.05})  # worse at the same measure: not kept
    assert best_policy.read_record(tmp_path)["policy_version"] == 30
    m.metrics.close()


def test_a_best_policy_measured_at_another_epsilon_is_replaced_by_the_first_at_the_runs(tmp_path):
    monitor(tmp_path).on_eval(result(30, 10.5, 10.2, 1006.0, 1007.5))  # judged greedily: confirmed
    config = Config(env=EnvConfig(id=ENV), run=RunConfig(target_return=10.0, eval_epsilon=0.1))
    m = RunMonitor(config, tmp_path, start_time=1000.0)  # the same directory, its config.json edited
    m.on_eval({**result(50, 7.0, None, 1002.0, 1002.5), "epsilon": 0.1})
    record = best_policy.read_record(tmp_path)
    assert record["policy_version"] == 50 and record["epsilon"] == 0.1
    m.metrics.close()


def test_a_best_policy_file_with_an_epsilon_outside_0_1_is_refused_naming_it(tmp_path):
    arrays = wire.decode_weights(payload(3))[1]
    body = {"policy_version": 3, "confirmed": False, "epsilon": 1.5, "screening": None, "confirmation": None}
    (tmp_path / best_policy.FILE).write_bytes(wire.encode(best_policy.KIND, {**body, "online": arrays}))
    with pytest.raises(best_policy.BestPolicyError, match="epsilon"):
        best_policy.read(tmp_path)


def test_summary_scores_of_a_record_are_its_confirmations_else_its_screenings_and_greedy_where_known():
    screened = {"screening": {"mean_return": 0.7}, "confirmation": None}
    assert best_policy.scores({**screened, "epsilon": 0.0}) == {"eval_return": 0.7, "greedy_return": 0.7}
    assert best_policy.scores({**screened, "epsilon": 0.1}) == {"eval_return": 0.7, "greedy_return": None}
    confirmed = {"epsilon": 0.1, "screening": {"mean_return": 12.0}, "confirmation": {"mean_return": 10.2}}
    confirmed["confirmation"]["greedy_mean_return"] = 23.0
    assert best_policy.scores(confirmed) == {"eval_return": 10.2, "greedy_return": 23.0}


def test_eval_names_how_the_kept_policy_was_chosen():
    from deploy.tools.policy import _how_chosen

    solved = {"confirmed": True, "confirmation": {"mean_return": 480.0, "episodes": 100}}
    assert _how_chosen(solved) == "confirmed"
    kept_below = {"confirmed": False, "confirmation": {"mean_return": 12.36, "episodes": 100}}
    assert _how_chosen(kept_below) == "confirmed below the target: 12.36 on 100 episodes"  # run.confirm_best
    assert _how_chosen({"confirmed": False, "confirmation": None}) == "not confirmed"
