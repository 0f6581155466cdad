"""The sweep's pieces that need no Ray: a trial's config and bundles, the best trial, the table, plot labels."""

import csv
import json
import os
import sys

import pytest

from common.config import load
from deploy.cli import tune as tune_cli
from deploy.cli.main import main as qfleet
from deploy.job.sweep.space import Param, SweepSpaceError
from deploy.job.sweep.sweep import (
    SweepSpec,
    best_row,
    metric_value,
    read_spec,
    trial_bundles,
    trial_config,
    write_best,
    write_trials,
)
from deploy.rundir.layout import LOCK_FILE, lock
from deploy.rundir.sweep_dir import STARTED_FILE, SWEEP_FILE, sweep_runs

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
    with pytest.raises((SweepSpaceError, ValueError), match=words.replace(".", r"\.")):
        spec(**change).check()


def test_without_ray_tune_the_command_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray.tune", None)  # an import of it raises ImportError
    assert tune_cli._need_tune("random") == "qfleet tune needs Ray Tune: pip install 'qfleet[tune]'"
    monkeypatch.delitem(sys.modules, "ray.tune")
    monkeypatch.setitem(sys.modules, "optuna", None)
    assert "--search optuna needs Optuna: pip install 'qfleet[tune]'" == tune_cli._need_tune("optuna")


# ---------------------------------------------------------------- one driver per sweep directory, as it started


def started_sweep(out, s=None):
    """A sweep directory as `qfleet tune --out` leaves it before its trials: sweep.json and its copy as started."""
    document = json.dumps((s or spec()).to_json(), indent=1)
    out.mkdir()
    (out / SWEEP_FILE).write_text(document)
    (out / STARTED_FILE).write_text(document)
    return out


def refused(capsys, *argv) -> str:
    """`qfleet tune ARGV`: exit 2 and one line, before Ray starts (nothing here starts it)."""
    assert qfleet(["tune", *map(str, argv)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("qfleet: "), err
    return err


def test_a_sweep_directory_another_tune_holds_is_refused_for_resume_and_out(tmp_path, capsys):
    out = started_sweep(tmp_path / "sweep")
    with lock(out):  # a driver running the sweep
        assert f"{out}: in use by a running qfleet (pid {os.getpid()})" in refused(capsys, "--resume", out)
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    space = tmp_path / "space.toml"
    space.write_text("[learner.lr]\nloguniform = [1e-4, 1e-2]\n")
    with lock(fresh):  # a new sweep there, not yet past its lock
        assert "in use by a running qfleet" in refused(
            capsys, "deploy/configs/cartpole.toml", "--space", space, "--out", fresh
        )
    assert sorted(p.name for p in fresh.iterdir()) == [LOCK_FILE]  # the refused one wrote nothing
    assert "holds files already" in refused(capsys, "deploy/configs/cartpole.toml", "--space", space, "--out", out)


@pytest.mark.parametrize(
    "edit, words",
    [
        (
            lambda d: d["space"][0].update(values=[1e-3, 1e-2]),
            "space: learner.lr loguniform [0.0001, 0.01] -> loguniform [0.001, 0.01]",
        ),
        (
            lambda d: d["space"].append({"key": "learner.gamma", "kind": "choice", "values": [0.9]}),
            "space: learner.gamma added (choice [0.9])",
        ),
        (lambda d: d["space"].pop(1), "space: replay.samples_per_insert removed"),
        (
            lambda d: d["base"].setdefault("learner", {}).update(batch_size=32),
            "base learner.batch_size: (absent) -> 32",
        ),
        (lambda d: d.update(trials=9), "trials: 4 -> 9"),
    ],
)
def test_a_resume_of_a_sweep_json_edited_since_it_started_is_refused_naming_the_change(tmp_path, capsys, edit, words):
    """Tune resumes the space, trials and scheduler it saved when the sweep started: an edited sweep.json
    would run the old sweep, then fail at the end on the new space. It is refused before anything runs."""
    out = started_sweep(tmp_path / "sweep")
    document = json.loads((out / SWEEP_FILE).read_text())
    edit(document)
    (out / SWEEP_FILE).write_text(json.dumps(document))
    err = refused(capsys, "--resume", out)
    assert f"{out / SWEEP_FILE}: edited since the sweep started ({words}" in err and "--out" in err
    assert sorted(p.name for p in out.iterdir()) == sorted([SWEEP_FILE, STARTED_FILE])  # no lock taken, nothing written
    (out / SWEEP_FILE).write_text((out / STARTED_FILE).read_text())  # put back: the spec reads again
    assert read_spec(out).space == SPACE


def test_a_sweep_from_before_the_started_copy_still_resumes_from_its_sweep_json(tmp_path):
    out = started_sweep(tmp_path / "sweep")
    (out / STARTED_FILE).unlink()
    assert read_spec(out).trials == 4


@pytest.mark.parametrize("name", ["trials.csv", "best.toml"])
def test_a_resume_whose_results_would_go_through_a_fifo_or_link_is_refused_before_it_runs(tmp_path, capsys, name):
    out = started_sweep(tmp_path / "sweep")
    os.mkfifo(out / name)
    assert f"{out / name}: not a regular file" in refused(capsys, "--resume", out)
    (out / name).unlink()
    (out / name).symlink_to(tmp_path / "elsewhere")
    assert f"{out / name}: a symbolic link" in refused(capsys, "--resume", out)
    assert not (tmp_path / "elsewhere").exists()


@pytest.mark.parametrize("where", ["missing", "file"])
def test_a_resume_of_something_that_is_no_sweep_directory_says_so(tmp_path, capsys, where):
    path = tmp_path / "x"
    if where == "file":
        path.write_text("{}")
    err = refused(capsys, "--resume", path)
    assert f"{path}: {'no such directory' if where == 'missing' else 'not a directory'}, so not a qfleet sweep" in err


def test_a_sweep_of_a_config_that_includes_a_base_sweeps_the_merged_config(tmp_path):
    """`qfleet tune deploy/configs/minatar-seaquest.toml`: the sweep's base (what best.toml and every trial
    start from) is the game's file over parts/minatar.toml, with --set over both, not the file's own keys."""
    from common.config import from_dict, load
    from deploy.cli.main import build_parser

    space = tmp_path / "space.toml"
    space.write_text("[learner.lr]\nloguniform = [1e-4, 1e-2]\n")
    config = "deploy/configs/minatar-seaquest.toml"
    args = build_parser().parse_args(["tune", config, "--space", str(space), "--set", "run.max_wall_s=60"])
    base = tune_cli._spec(args).base
    assert "include" not in base and base["env"]["image_layout"] == "hwc" and base["learner"]["network"] == "small_cnn"
    assert from_dict(base) == load(config, ["run.max_wall_s=60"])
