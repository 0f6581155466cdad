"""`qfleet.Run`: a run directory on disk or in an object store, read as values."""

from __future__ import annotations

import os
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from common import storage
from common.config import Config
from deploy.rundir.layout import METRICS_FILE, SUMMARY_FILE, RunDirError
from deploy.tools.policy import Policy


class Run:
    """A run directory (a local path, or an object store URI such as
    s3://bucket/prefix, read through a local copy made once and removed by
    close() or at the end of a `with` block).

    summary      summary.json as a dict (None while the run has none: still running, or killed before its end)
    config       the run's validated Config (config.json)
    metrics()    metrics.jsonl's rows, a list of dicts; metrics_frame() the same as a pandas DataFrame
    policy()     its best policy (else its latest checkpoint's network) to act with
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.location = str(path)  # what was given: the path, or the store URI
        self._copies = ExitStack()
        if storage.is_uri(self.location):
            from deploy.cli.store import reaching
            from deploy.rundir.storage import PLOT_FILES, POLICY_FILES, local_copy

            files = sorted({*POLICY_FILES, *PLOT_FILES})
            self.path = Path(
                reaching(self.location, lambda: self._copies.enter_context(local_copy(self.location, files=files)))
            )
        else:
            self.path = Path(storage.local_path(self.location)).absolute()  # a later chdir leaves it valid
            if not self.path.is_dir():
                raise RunDirError(f"{self.location}: no such run directory")

    def __repr__(self) -> str:
        summary = self.summary or {}
        return f"Run({self.location!r}, status={summary.get('status', 'unknown')!r}, solved={summary.get('solved')})"

    def __enter__(self) -> Run:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Remove the local copy of a run in an object store (nothing for a local run)."""
        self._copies.close()

    @property
    def summary(self) -> dict[str, Any] | None:
        from deploy.tools.runs import _json_object

        summary, problem = _json_object(self.path / SUMMARY_FILE)
        if problem:
            raise RunDirError(f"{self.location}: {problem}")
        return summary

    @property
    def config(self) -> Config:
        from deploy.rundir import checkpoint

        return checkpoint.read_config(self.path)

    def metrics(self) -> list[dict[str, float]]:
        """metrics.jsonl's rows in order: each has `step` (env steps) and `time` (Unix seconds), and its scalars."""
        from deploy.tools.plot import PlotError, read_metrics

        try:
            return read_metrics(self.path / METRICS_FILE)
        except PlotError as e:
            raise RunDirError(str(e)) from None

    def metrics_frame(self):
        """metrics() as a pandas DataFrame (pandas is not a dependency of qfleet: it must be installed)."""
        try:
            import pandas
        except ImportError:
            raise ImportError("Run.metrics_frame needs pandas: pip install pandas (or use Run.metrics())") from None
        return pandas.DataFrame(self.metrics())

    def policy(self, latest: bool = False, seed: int | None = None) -> Policy:
        """The run's best policy (best-policy.msgpack), or with `latest` its
        latest checkpoint's network, to act with (seed: its epsilon draws)."""
        from deploy.tools.policy import load_policy

        return Policy(load_policy(self.path, latest=latest), seed=seed)
