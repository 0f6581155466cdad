"""deploy/job/monitor.py: when a run counts as solved, and the time it reports."""

import io
import time

import pytest

from common.config import load
from deploy.job.monitor import Counters, RunMonitor
from deploy.rundir.layout import snapshot_name

T0 = time.time()  # the command's start, so the wall budget is far away


def monitor(tmp_path) -> RunMonitor:
    m = RunMonitor(load(None, ["run.target_return=475.0"]), tmp_path, start_time=T0, stream=io.StringIO())
    m.counters = Counters(env_steps=5_000, updates=300)
    return m


def test_solve_time_is_the_start_of_the_first_evaluation_at_the_target(tmp_path):
    m = monitor(tmp_path)
    m.on_eval({"mean_return": 300.0, "min_return": 200.0, "started": T0 + 4.0, "time": T0 + 4.1})
    assert m.should_stop() is None
    m.on_eval({"mean_return": 480.0, "min_return": 400.0, "started": T0 + 6.0, "time": T0 + 6.2})
    m.on_eval({"mean_return": 500.0, "min_return": 500.0, "started": T0 + 7.0, "time": T0 + 7.1})
    assert m.should_stop() == "solved"
    s = m.summary()
    assert s["solved"] and abs(s["time_to_solve_s"] - 6.0) < 1e-6  # not 6.2 (its end), not 7.0 (a later one)
    assert s["final_eval_return"] == 480.0 and s["best_eval_return"] == 500.0
    m.metrics.close()


def test_an_evaluation_below_the_target_does_not_solve(tmp_path):
    m = monitor(tmp_path)
    m.on_eval({"mean_return": 474.9, "min_return": 300.0, "started": T0 + 2.0, "time": T0 + 2.1})
    assert m.should_stop() is None and not m.summary()["solved"]
    m.metrics.close()


@pytest.mark.parametrize(
    "stop_reason, keep, kept",
    [
        ("max_wall_s", False, False),
        ("solved", False, False),
        ("interrupted", False, True),
        ("max_env_steps", True, True),
    ],
)
def test_a_finished_run_drops_its_replay_snapshots_unless_kept(tmp_path, stop_reason, keep, kept):
    """A finished run cannot be resumed, so its snapshots (as large as the replay) go; an interrupted one keeps them."""
    from common.config import Config, RunConfig

    m = RunMonitor(Config(run=RunConfig(keep_replay_snapshots=keep)), tmp_path, start_time=T0, stream=io.StringIO())
    (tmp_path / snapshot_name(0)).write_bytes(b"snapshot")
    m.stop_reason = stop_reason
    summary = m.finish()
    assert summary["status"] == ("interrupted" if stop_reason == "interrupted" else "finished")
    assert (tmp_path / snapshot_name(0)).exists() == kept


def test_a_resumed_runs_solve_time_and_rates_count_all_its_sessions(tmp_path):
    """100 s spent before the resume: the solve 5 s into this session is at 105 s of the run, and the rates
    divide the run's counters (all sessions) by the run's time (all sessions)."""
    now = time.time()
    m = RunMonitor(
        load(None, ["run.target_return=475.0", "run.confirm_episodes=0"]),
        tmp_path,
        start_time=now - 10.0,
        stream=io.StringIO(),
        earlier_s=100.0,
    )
    m.counters = Counters(env_steps=220_000, updates=1_100)
    m.on_eval({"mean_return": 480.0, "min_return": 400.0, "started": now - 5.0, "time": now - 4.9})
    s = m.summary()
    assert s["time_to_solve_s"] == pytest.approx(105.0, abs=0.01)
    assert s["env_steps_per_s"] == pytest.approx(220_000 / s["total_wall_s"]) and s["total_wall_s"] >= 110.0
    assert s["updates_per_s"] == pytest.approx(1_100 / s["total_wall_s"])


def test_the_returns_are_logged_at_eval_epsilon_and_the_confirmations_greedy_beside(tmp_path):
    import json

    stream = io.StringIO()
    m = RunMonitor(
        load(None, ["run.target_return=10.0", "run.eval_epsilon=0.1"]), tmp_path, start_time=T0, stream=stream
    )
    m.counters = Counters(env_steps=5_000, updates=300)
    screening = {"mean_return": 8.0, "min_return": 1.0, "epsilon": 0.1, "started": T0 + 1.0, "time": T0 + 1.1}
    m.on_eval({**screening, "policy_version": 7, "solved": False})
    confirmation = {"mean_return": 10.5, "min_return": 2.0, "epsilon": 0.1, "greedy_mean_return": 24.0}
    m.on_eval({**screening, "mean_return": 11.0, "policy_version": 9, "solved": True, "confirmation": confirmation})
    summary = m.finish()
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["charts/eval_return"] for r in rows if "charts/eval_return" in r] == [8.0, 11.0]
    assert [r["charts/eval_greedy_return"] for r in rows if "charts/eval_greedy_return" in r] == [24.0]
    assert [r["charts/confirm_return"] for r in rows if "charts/confirm_return" in r] == [10.5]
    assert (summary["eval_epsilon"], summary["final_eval_return"], summary["final_greedy_return"]) == (0.1, 10.5, 24.0)
    assert "; eval 10.50 at epsilon 0.1 (greedy 24.00); " in stream.getvalue()


def test_the_final_line_gives_the_counts_at_the_solve_and_those_the_run_ended_at(tmp_path):
    m = monitor(tmp_path)  # 5,000 env steps, 300 updates when it solves
    m.on_eval({"mean_return": 480.0, "min_return": 400.0, "started": T0 + 6.0, "time": T0 + 6.2})
    m.tick(Counters(env_steps=485_425, updates=3_000))  # trained on: the last progress line's counts
    assert m.should_stop(interrupted=True) == "interrupted"
    m.finish()
    (line,) = [line for line in m.stream.getvalue().splitlines() if line.startswith("CartPole-v1: ")]
    assert line.startswith(
        "CartPole-v1: solved in 6.0s at 5,000 env steps, 300 updates; eval 480.00; "
        "trained on until interrupted at 485,425 env steps, 3,000 updates; summary: "
    ), line
    assert "[" in m.stream.getvalue().splitlines()[0] and "steps   485,425" in m.stream.getvalue()


def test_a_budget_without_a_solve_says_which_budget_and_the_counts_it_ended_at(tmp_path):
    m = monitor(tmp_path)
    m.on_eval({"mean_return": 120.0, "min_return": 20.0, "started": T0 + 2.0, "time": T0 + 2.1})
    m.tick(Counters(env_steps=2_000_000, updates=9_000))
    assert m.should_stop() == "max_env_steps"
    m.finish()
    assert (
        "CartPole-v1: not solved, trained to its step budget (run.max_env_steps); eval 120.00; 2,000,000 env steps, "
        "9,000 updates; summary: "
    ) in m.stream.getvalue()


def test_the_live_line_keeps_a_runs_own_solve_criterion_and_says_when_the_rate_limiter_holds_collection(tmp_path):
    m = monitor(tmp_path)
    m.extra["q_error"] = 0.123  # an exact model's criterion
    m.tick(Counters(env_steps=5_000, updates=300, replay_size=4_000, policy_lag=4164.0))
    narrow = m.progress_line(width=60)
    assert "q_error 0.123" in narrow and "lag" not in narrow  # lag goes first, the criterion stays
    # The limiter refuses inserts while the learner catches up: no steps, and the line says why.
    m._rate_mark = (time.time() - 2.0, 5_000, 300)
    m.tick(Counters(env_steps=5_000, updates=340, scalars={"replay/refused_inserts": 12}))
    assert "collection held by replay.samples_per_insert" in m.progress_line()
    assert "held by samples_per_insert" in m.progress_line(width=70)
    m._rate_mark = (time.time() - 2.0, 5_000, 340)
    m.tick(Counters(env_steps=9_000, updates=380, scalars={"replay/refused_inserts": 12}))  # flowing again
    assert "held" not in m.progress_line()
    m.metrics.close()


def test_the_live_line_names_a_few_stalled_components_and_counts_the_rest(tmp_path):
    # 64 collectors silent at once (a slow start on 2 cores) would fill the line with names.
    m = monitor(tmp_path)
    stalled = [f"collector {i} {40 - i}s" for i in range(20)]
    m.tick(Counters(env_steps=5_000, updates=300, replay_size=4_000, stalled=stalled))
    line = m.progress_line()
    assert "STALLED collector 0 40s, collector 1 39s, collector 2 38s +17 more" in line
    assert "collector 3 " not in line
    m.tick(Counters(env_steps=5_000, updates=300, replay_size=4_000, stalled=stalled[:2]))
    assert "STALLED collector 0 40s, collector 1 39s  " in m.progress_line()
    m.metrics.close()
