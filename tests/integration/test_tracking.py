"""run.tracking: a CartPole run in a real MLflow server (started by the
tests, on 127.0.0.1, SQLite and a local artifact root) and a server stopped
mid-run. W&B offline, its run file read back: test_python_api.py's
config-built run."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from tracking_servers import MlflowServer
from waiting import wait_until

from deploy.tracking import flatten


def train(out: Path, *sets: str, env: dict | None = None, config: str | None = None, local: bool = False):
    argv = [sys.executable, "-m", "deploy.cli", "train", *([config] if config else []), "--out", str(out)]
    argv += [a for s in sets for a in ("--set", s)] + (["--local"] if local else [])
    return subprocess.Popen(argv, env={**os.environ, **(env or {})}, stderr=subprocess.PIPE, text=True)


def rows_of(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def mlflow_run(client, name: str):
    experiment = client.get_experiment_by_name("qfleet")
    found = client.search_runs([experiment.experiment_id], filter_string=f"attributes.run_name = '{name}'")
    assert len(found) == 1, found
    return found[0]


@pytest.fixture(scope="module")
def spare_server(tmp_path_factory):
    """A second server, for the test that kills one: started with the module's first test and not
    waited for, so it boots while that test trains (its start is CI's time otherwise)."""
    server = MlflowServer(tmp_path_factory.mktemp("spare-mlflow"), wait=False)
    yield server
    server.stop()


def test_a_cartpole_run_is_in_mlflow_with_its_params_every_metric_row_and_its_best_policy(
    mlflow_server, spare_server, tmp_path
):
    out = tmp_path / "tracked"
    # --local: the tracker is the driver's in either runner (test_tune.py's trials track on Ray).
    job = train(out, "run.tracking=mlflow", env={"MLFLOW_TRACKING_URI": mlflow_server.uri}, local=True)
    _, err = job.communicate(timeout=300)
    assert job.returncode == 0, err
    assert "warning: tracking" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["solved"]

    client = mlflow_server.client()
    run = mlflow_run(client, "tracked")
    assert run.info.status == "FINISHED" and run.data.tags["qfleet.solved"] == "True"
    # Params: the whole validated config, flattened, each value as config.json has it.
    config = json.loads((out / "config.json").read_text())
    assert run.data.params == {k: str(v) for k, v in flatten(config).items()}
    # Every metrics.jsonl row is a step of each metric it holds, in order, with its env steps and time.
    rows = rows_of(out)
    keys = {k for row in rows for k in row} - {"step", "time"}
    assert {"charts/eval_return", "charts/env_steps_per_s", "charts/confirm_return"} <= keys
    for key in keys:
        history = client.get_metric_history(run.info.run_id, key)
        written = [row for row in rows if key in row]
        assert len(history) == len(written), key
        assert sorted((m.step, m.value) for m in history) == sorted((r["step"], r[key]) for r in written), key
    # The summary and the run's files as artifacts; the best policy byte for byte.
    names = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"best-policy.msgpack", "summary.json", "config.json", "plot.png"} <= names
    local = client.download_artifacts(run.info.run_id, "best-policy.msgpack", str(tmp_path))
    assert Path(local).read_bytes() == (out / "best-policy.msgpack").read_bytes()


def test_a_tracking_server_stopped_mid_run_is_said_once_and_the_run_still_solves(spare_server, tmp_path):
    server = spare_server  # not the session's: it is killed mid-run
    server.wait()
    try:
        job = train(tmp_path / "stopped", "run.tracking=mlflow", env={"MLFLOW_TRACKING_URI": server.uri})
        client = server.client()

        def some_metrics() -> bool:
            experiment = client.get_experiment_by_name("qfleet")
            found = experiment and client.search_runs(
                [experiment.experiment_id], filter_string="attributes.run_name = 'stopped'"
            )
            return bool(found) and bool(found[0].data.metrics)

        wait_until(some_metrics, 120, "the run's first metrics in the tracking server", poll_s=0.5)
        server.stop()  # killed mid-run: every request from here is refused
        stopped = time.monotonic()
        _, err = job.communicate(timeout=300)
    finally:
        server.stop()
    assert job.returncode == 0, err
    warnings = [line for line in err.splitlines() if "warning: tracking" in line]
    assert len(warnings) == 1, err  # said once
    assert f"mlflow at {server.uri}" in warnings[0] and "metrics.jsonl has every row" in warnings[0]
    summary = json.loads((tmp_path / "stopped" / "summary.json").read_text())
    assert summary["solved"] and summary["status"] == "finished"
    assert time.monotonic() - stopped < 120  # the end did not wait on the dead server for long


def test_tracking_is_refused_in_one_line_before_the_run_where_it_cannot_work(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    job = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "train", "--local", "--out", str(tmp_path / "r")]
        + ["--set", "run.tracking=mlflow"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert job.returncode == 2
    assert job.stderr.strip().splitlines() == [
        "qfleet: run.tracking = 'mlflow' needs MLFLOW_TRACKING_URI, the tracking server's address "
        "(e.g. http://127.0.0.1:5000), as MLflow's own clients take it"
    ]
    assert not (tmp_path / "r").exists()
