"""`qfleet resume` of a run that is over (solved, or at its budget) is refused in one line and changes nothing."""

import json

import pytest

from deploy.cli.main import main
from deploy.rundir.layout import finished


def write_summary(run_dir, **fields):
    summary = {"env_id": "CartPole-v1", "status": "finished", "solved": False, "time_to_solve_s": None, **fields}
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return (run_dir / "summary.json").read_bytes()


@pytest.mark.parametrize(
    "fields, why",
    [
        ({"solved": True, "time_to_solve_s": 6.83, "stop_reason": "solved"}, "solved in 6.8s"),
        ({"stop_reason": "max_wall_s"}, "at its budget (max_wall_s)"),
        ({"solved": True, "time_to_solve_s": 3.0, "stop_reason": "max_env_steps"}, "at its budget (max_env_steps)"),
    ],
)
def test_a_finished_run_is_refused_in_one_line_and_its_summary_is_untouched(tmp_path, capsys, fields, why):
    before = write_summary(tmp_path, **fields)
    assert main(["resume", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"qfleet: {tmp_path}: this run is finished ({why}); there is nothing to resume"]
    assert (tmp_path / "summary.json").read_bytes() == before


@pytest.mark.parametrize(
    "fields",
    [
        {"status": "interrupted", "stop_reason": "interrupted"},
        {"status": "failed", "stop_reason": None, "error": "the env kept raising"},
    ],
)
def test_an_interrupted_or_failed_run_may_be_resumed(tmp_path, fields):
    write_summary(tmp_path, **fields)
    assert finished(tmp_path) is None


def test_a_run_without_a_readable_summary_may_be_resumed(tmp_path):
    assert finished(tmp_path) is None  # killed before it wrote one
    (tmp_path / "summary.json").write_text("[1, 2")
    assert finished(tmp_path) is None
    (tmp_path / "summary.json").write_text("[1, 2]")
    assert finished(tmp_path) is None
