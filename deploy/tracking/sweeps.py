"""A `qfleet tune` sweep in a tracker: its trials as one group.

MLflow: a parent run for the sweep (its directory's name, the sweep's
settings as params, trials.csv and best.toml as artifacts at its end), each
trial a child run of it (QFLEET_MLFLOW_PARENT_RUN_ID in the trial's
environment). W&B: the trials in one group, the sweep's name. The parent's
id is kept in the sweep directory (tracking.json), so a resumed sweep files
its new trials under the same parent.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from common.files import read_bounded, write_atomic
from deploy.tracking import flatten

FILE = "tracking.json"
NAME_ENV = "QFLEET_TRACKING_NAME"  # a trial's name in the tracker (its run directory is RUN/run)


class SweepTracking:
    """What a sweep's trials need in their environment to be filed together, and the sweep's own end."""

    def __init__(self, kind: str, env: dict[str, str], parent: str | None = None, stream=None):
        self.kind, self.env, self.parent, self.stream = kind, env, parent, stream

    def finish(self, files: list[Path], failed: bool = False) -> None:
        if self.kind != "mlflow" or self.parent is None:
            return
        try:
            from mlflow.tracking import MlflowClient

            client = MlflowClient(tracking_uri=os.environ.get("MLFLOW_TRACKING_URI", ""))
            for path in files:
                if path.is_file():
                    client.log_artifact(self.parent, str(path))
            client.set_terminated(self.parent, "FAILED" if failed else "FINISHED")
        except Exception as e:  # noqa: BLE001 - the sweep's results are on disk; the tracker's copy is extra
            _warn(self.stream, f"the sweep's end: {type(e).__name__}: {str(e)[:200]}")


def open_sweep(kind: str, experiment: str, out_dir: Path, about: dict[str, Any], stream) -> SweepTracking:
    """The sweep's group in the tracker (made once, found again on a resume); a tracker out of reach is
    said once, and the trials are still tracked each on its own."""
    if kind == "wandb":
        env = {"WANDB_RUN_GROUP": out_dir.name}
        return SweepTracking(kind, {**env, **_passed_on("WANDB_MODE", "WANDB_API_KEY", "WANDB_BASE_URL")})
    if kind != "mlflow":
        return SweepTracking(kind, {})
    from deploy.tracking.mlflow_backend import PARENT_ENV, open_run

    env = _passed_on("MLFLOW_TRACKING_URI", "MLFLOW_TRACKING_TOKEN")
    kept = _kept(out_dir)
    if kept is not None:
        return SweepTracking(kind, {**env, PARENT_ENV: kept}, kept, stream)
    try:
        from mlflow.tracking import MlflowClient

        client = MlflowClient(tracking_uri=env.get("MLFLOW_TRACKING_URI", ""))
        tags = {"qfleet.sweep_dir": str(out_dir), "qfleet.kind": "sweep"}
        parent = open_run(client, experiment, out_dir.name, flatten(about), tags)
    except Exception as e:  # noqa: BLE001 - as every tracker failure: said once, the sweep goes on
        _warn(stream, f"{type(e).__name__}: {str(e)[:200]}; the trials are tracked without a parent")
        return SweepTracking(kind, env)
    write_atomic(out_dir / FILE, json.dumps({"mlflow_parent_run_id": parent}).encode())
    return SweepTracking(kind, {**env, PARENT_ENV: parent}, parent, stream)


def _kept(out_dir: Path) -> str | None:
    try:
        kept = json.loads(read_bounded(out_dir / FILE, 4096, "a sweep's tracking.json"))
    except (OSError, ValueError):
        return None
    parent = kept.get("mlflow_parent_run_id") if isinstance(kept, dict) else None
    return parent if isinstance(parent, str) and parent.isalnum() else None


def _passed_on(*names: str) -> dict[str, str]:
    return {name: os.environ[name] for name in names if os.environ.get(name)}


def _warn(stream, why: str) -> None:
    if stream is not None:
        stream.write(f"qfleet: warning: tracking (the sweep): {why}\n")
        stream.flush()
