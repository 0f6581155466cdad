"""run.tracking = "mlflow": a run in an MLflow tracking server (MLFLOW_TRACKING_URI).

Params are the whole validated config, flattened (learner.lr, ...); each
metrics.jsonl row is one step of its metrics (step: env steps, timestamp:
the row's time); the summary is summary.json as an artifact and its
headline numbers as tags; the best policy, config.json and plot.png are
artifacts. A `qfleet tune` trial is a child of its sweep's run
(QFLEET_MLFLOW_PARENT_RUN_ID, set by the sweep).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

PARENT_ENV = "QFLEET_MLFLOW_PARENT_RUN_ID"
MAX_PARAMS, MAX_METRICS = 100, 1000  # MLflow's own limits on one log_batch
MAX_PARAM_CHARS = 6000

# A server that is down must not hold the run's end for minutes: MLflow retries
# 7 times with a doubling wait and waits 120 s per request unless told otherwise
# (mlflow.environment_variables); a user's own settings are kept.
os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "2")
os.environ.setdefault("MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR", "1")
os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "10")


def open_run(client, experiment: str, name: str, params: dict[str, Any], tags: dict[str, str]) -> str:
    """A new run in `experiment` (made if absent) with its tags and params; its id."""
    from mlflow.entities import Param

    found = client.get_experiment_by_name(experiment)
    experiment_id = found.experiment_id if found is not None else client.create_experiment(experiment)
    run_id = client.create_run(experiment_id, run_name=name, tags=tags).info.run_id
    items = [Param(k, str(v)[:MAX_PARAM_CHARS]) for k, v in sorted(params.items())]
    for i in range(0, len(items), MAX_PARAMS):
        client.log_batch(run_id, params=items[i : i + MAX_PARAMS])
    return run_id


class MlflowBackend:
    def __init__(self, experiment: str):
        from mlflow.tracking import MlflowClient

        self.uri = os.environ.get("MLFLOW_TRACKING_URI", "")
        self.experiment = experiment
        self.client = MlflowClient(tracking_uri=self.uri)
        self.run_id: str | None = None

    def start(self, name: str, params: dict[str, Any], tags: dict[str, str]) -> None:
        parent = os.environ.get(PARENT_ENV)
        if parent:
            tags = {**tags, "mlflow.parentRunId": parent}
        self.run_id = open_run(self.client, self.experiment, name, params, tags)

    def log(self, rows: list[dict[str, float]]) -> None:
        from mlflow.entities import Metric

        assert self.run_id is not None, "start() comes first"
        metrics = [
            Metric(key, value, int(row["time"] * 1000), int(row["step"]))
            for row in rows
            for key, value in row.items()
            if key not in ("step", "time")
        ]
        for i in range(0, len(metrics), MAX_METRICS):
            self.client.log_batch(self.run_id, metrics=metrics[i : i + MAX_METRICS])

    def finish(self, summary: dict[str, Any], files: list[Path]) -> None:
        assert self.run_id is not None, "start() comes first"
        headline = {
            k: summary.get(k) for k in ("status", "solved", "stop_reason", "time_to_solve_s", "final_eval_return")
        }
        for key, value in headline.items():
            self.client.set_tag(self.run_id, f"qfleet.{key}", str(value))
        self.client.log_dict(self.run_id, summary, "summary.json")
        for path in files:
            if path.is_file():
                self.client.log_artifact(self.run_id, str(path))
        status = {"finished": "FINISHED", "interrupted": "KILLED"}.get(summary.get("status", ""), "FAILED")
        self.client.set_terminated(self.run_id, status)
