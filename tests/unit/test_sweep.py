"""The sweep's pieces that need no Ray: a trial's config and bundles, the best trial, the table, plot labels."""

import csv
import json
import sys

import pytest

from common.config import load
from deploy.cli import tune as tune_cli
from deploy.job.sweep import (
    SweepSpec,
    best_row,
    metric_value,
    read_spec,
    trial_bundles,
    trial_config,
    write_best,
    write_trials,
)
from deploy.job.sweep_space import Param, SpaceError
from deploy.rundir.sweep_dir import SWEEP_FILE, sweep_runs

BASE = {"env": {"id": "CartPole-v1"}, "run": {"max_wall_s": 600.0}}
SPACE = [Param("learner.lr", "loguniform", (1e-4, 1e-2)), Param("replay.samples_per_insert", "choice", (1, 2, 4))]


def spec(**kw) -> SweepSpec:
    return SweepSpec(**{"config_path": "cartpole.toml", "base": BASE, "space": SPACE, "trials": 4, **kw})


def row(trial, lr, spi, best, solved_at):
    return {
        "trial": trial,
        "learner.lr": lr,
        "replay.samples_per_insert": spi,
        "status": "solved" if solved_at else "stopped early",
        "best_eval_return": best,
        "time_to_solve_s": solved_at,
        "env_steps": 1,
        "trial_s": 1.0,
        "nodes": "",
        "run_dir": "",
        "error": "",
    }


def test_a_trial_runs_its_values_within_the_budget_packed_into_its_placement_group():
    config = trial_config(spec(budget_s=45.0), {"learner.lr": 0.003, "replay.samples_per_insert": 2})
    assert (config.learner.lr, config.replay.samples_per_insert, config.run.max_wall_s, config.placement.mode) == (
        0.003,
        2,
        45.0,
        "pack",
    )
    # The learner's bundle (the trial's own process), then everything packed beside it.
    assert trial_bundles(config) == [{"CPU": 1.0}, {"CPU": 1.0}]
    assert trial_bundles(config, 0.5) == [{"CPU": 0.5}, {"CPU": 0.5}]


def test_the_best_trial_is_the_solved_one_by_the_metric():
    rows = [
        row("a", 1e-3, 1, 500.0, 30.0),
        row("b", 2e-3, 2, 500.0, 12.0),
        row("c", 3e-3, 4, 480.0, None),
        row("d", 4e-3, 1, None, None),
    ]
    assert best_row(spec(metric="time_to_solve"), rows)["trial"] == "b"
    assert best_row(spec(metric="eval_return"), rows)["trial"] == "b"  # 500 twice: the faster solve
    assert best_row(spec(), [rows[2], rows[3]])["trial"] == "c"
    assert best_row(spec(), [rows[3]]) is None


def test_an_unsolved_trial_counts_two_budgets_of_time():
    s = spec(metric="time_to_solve", budget_s=60.0)
    assert metric_value(s, {"time_to_solve_s": 12.5}) == 12.5
    assert metric_value(s, {"time_to_solve_s": None, "eval_return": 400.0}) == 120.0
    assert metric_value(spec(), {"eval_return": 400.0}) == 400.0


def test_best_toml_is_the_base_config_with_the_trials_values_and_the_base_budget(tmp_path):
    best = row("trial_x", 0.0012345678901234, 4, 500.0, 9.0)
    write_best(spec(budget_s=60.0), best, tmp_path / "best.toml")
    config = load(tmp_path / "best.toml")
    assert (config.learner.lr, config.replay.samples_per_insert, config.run.max_wall_s) == (
        0.0012345678901234,
        4,
        600.0,
    )


def test_trials_csv_keeps_the_values_exactly_and_labels_the_sweeps_plot(tmp_path):
    s = spec()
    rows = [row("trial_ab_00000", 0.0012345678901234, 2, 500.0, 9.0), row("trial_ab_00001", 0.005, 4, 100.0, None)]
    (tmp_path / SWEEP_FILE).write_text(json.dumps(s.to_json()))
    write_trials(rows, tmp_path / "trials.csv", s)
    with open(tmp_path / "trials.csv") as f:
        read = list(csv.DictReader(f))
    assert float(read[0]["learner.lr"]) == 0.0012345678901234 and read[1]["time_to_solve_s"] == ""
    for r in rows:
        (tmp_path / r["trial"] / "run").mkdir(parents=True)
        (tmp_path / r["trial"] / "run" / "metrics.jsonl").write_text("")
    labels = [label for _, label in sweep_runs(tmp_path)]
    assert labels == ["00000 lr=0.001235 samples_per_insert=2", "00001 lr=0.005 samples_per_insert=4"]
    assert read_spec(tmp_path).space == SPACE


@pytest.mark.parametrize(
    "change, words",
    [
        ({"trials": 0}, "--trials"),
        ({"budget_s": -1.0}, "--budget-s"),
        ({"concurrent": 0}, "--concurrent"),
        ({"metric": "loss"}, "--metric"),
        ({"base": {"env": {"id": "CartPole-v1"}, "learner": {"lr": 5.0}}}, "learner.lr"),
    ],
)
def test_a_spec_it_cannot_run_is_refused(change, words):
    with pytest.raises((SpaceError, ValueError), match=words.replace(".", r"\.")):
        spec(**change).check()


def test_without_ray_tune_the_command_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray.tune", None)  # an import of it raises ImportError
    assert tune_cli._need_tune("random") == "qfleet tune needs Ray Tune: pip install 'qfleet[tune]'"
    monkeypatch.delitem(sys.modules, "ray.tune")
    monkeypatch.setitem(sys.modules, "optuna", None)
    assert "--search optuna needs Optuna: pip install 'qfleet[tune]'" == tune_cli._need_tune("optuna")
