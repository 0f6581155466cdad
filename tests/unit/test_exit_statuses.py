"""The one map from what a job raises to `qfleet train`'s exit status and line
(deploy/cli/spine.py): refusals exit 2, anything that fails once the job runs
exits 1 with "run failed"."""

import pytest

import deploy.job.local
from common.wire import WireError
from deploy.cli.main import main
from deploy.job.errors import InputError, JobError, ResourceError
from deploy.job.ray.ray_session import InsecureRayError
from deploy.rundir.layout import RunDirError


@pytest.mark.parametrize(
    "error, status, line",
    [
        (InputError("env 'x' does not import in a worker"), 2, "qfleet: env 'x' does not import in a worker"),
        (ResourceError("no node has 1 GPU"), 2, "qfleet: no node has 1 GPU"),
        (InsecureRayError("RAY_AUTH_MODE=disabled"), 2, "qfleet: RAY_AUTH_MODE=disabled"),
        (JobError("the learner failed"), 1, "qfleet: run failed: the learner failed"),
        # Raised once the run has started: its run directory (full, gone) fails a run, it refuses nothing.
        (RunDirError("runs/x: cannot write summary.json"), 1, "qfleet: run failed: runs/x: cannot write summary.json"),
        # Any other refusal from inside a running job is a fault of the run, not the user's input.
        (WireError("learner_checkpoint.updates: expected int"), 1, "qfleet: run failed: learner_checkpoint.updates"),
    ],
    ids=lambda v: type(v).__name__ if isinstance(v, Exception) else None,
)
def test_what_a_running_job_raises_is_one_line_and_its_exit_status(monkeypatch, tmp_path, capsys, error, status, line):
    def raising(*args, **kwargs):
        raise error

    monkeypatch.setattr(deploy.job.local, "run_local", raising)
    code = main(["train", "deploy/configs/gridworld.toml", "--local", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == status
    assert len(err) == 1 and err[0].startswith(line), err
