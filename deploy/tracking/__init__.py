"""A run's metrics in an experiment tracker (run.tracking = "mlflow" | "wandb"),
beside metrics.jsonl, never in its way.

The driver hands the Tracker what it writes (the config once, each metrics
row as it is written, the summary and the run's files at the end); a
thread of the tracker's own sends them on. A tracker that is down, slow or
refusing never stops or slows the run: its first failure is said once on
the terminal and the tracker is off for the rest of the run; metrics.jsonl
stays the source of truth (rows it holds that a tracker missed can be sent
again from it). Each backend (mlflow_backend.py, wandb_backend.py) is one small class with
start, log, finish; its package is the `tracking` extra.
"""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Protocol

from common.errors import RefusedInput

BACKENDS = ("none", "mlflow", "wandb")
QUEUE_ROWS = 100_000  # rows waiting for a slow tracker; past it they are dropped (and said once)
FINISH_WAIT_S = 30.0  # the most the end of a run waits for its tracker to take what is left
BATCH_ROWS = 200  # rows sent in one request


class TrackingError(RefusedInput):
    """run.tracking cannot be used here (its extra or its server's address is missing)."""


class Backend(Protocol):
    """One tracker's client. Called from the Tracker's thread only; any exception
    turns the tracker off (said once)."""

    def start(self, name: str, params: dict[str, Any], tags: dict[str, str]) -> None: ...

    def log(self, rows: list[dict[str, float]]) -> None: ...

    def finish(self, summary: dict[str, Any], files: list[Path]) -> None: ...


def flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"learner": {"lr": 1e-3}} -> {"learner.lr": 1e-3}: a config as a tracker's params."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def check(kind: str) -> None:
    """TrackingError in one line where run.tracking = kind cannot work here: before the run starts."""
    if kind == "none":
        return
    module = {"mlflow": "mlflow", "wandb": "wandb"}[kind]
    try:
        __import__(module)
    except ImportError:
        raise TrackingError(
            f"run.tracking = {kind!r} needs the {module} package: pip install 'qfleet[tracking]'"
        ) from None
    if kind == "mlflow" and not os.environ.get("MLFLOW_TRACKING_URI"):
        raise TrackingError(
            "run.tracking = 'mlflow' needs MLFLOW_TRACKING_URI, the tracking server's address "
            "(e.g. http://127.0.0.1:5000), as MLflow's own clients take it"
        )


def backend_for(kind: str, run_dir: Path, experiment: str) -> Backend:
    if kind == "mlflow":
        from deploy.tracking.mlflow_backend import MlflowBackend

        return MlflowBackend(experiment)
    from deploy.tracking.wandb_backend import WandbBackend

    return WandbBackend(experiment, run_dir)


class Tracker:
    """Sends a run's rows to a Backend on a thread of its own, made there too
    (importing MLflow or W&B takes seconds: not the run's). Every method
    returns at once (finish waits at most FINISH_WAIT_S). where: the tracker,
    as its warnings name it."""

    def __init__(
        self,
        make_backend: Callable[[], Backend],
        where: str,
        stream,
        name: str,
        params: dict[str, Any],
        tags: dict[str, str],
    ):
        self.make_backend, self.where, self.stream = make_backend, where, stream
        self.backend: Backend | None = None
        self.sent_rows = 0
        self._queue: queue.Queue[tuple[str, Any]] = queue.Queue(QUEUE_ROWS)
        self._off = threading.Event()  # set at the first failure: everything after is dropped
        self._dropped = 0
        self._thread = threading.Thread(target=self._send, name="qfleet-tracker", daemon=True)
        self._queue.put(("start", (name, params, tags)))
        self._thread.start()

    def log(self, row: dict[str, float]) -> None:
        """One metrics.jsonl row (its step, time and scalars), as it was written."""
        if self._off.is_set():
            return
        try:
            self._queue.put_nowait(("row", row))
        except queue.Full:
            self._dropped += 1
            if self._dropped == 1:
                self._warn("it is too slow: rows are dropped from here (metrics.jsonl has them all)")

    def finish(self, summary: dict[str, Any], files: list[Path]) -> None:
        """The summary and the run's files (best policy, plot), then the tracker's own end, within FINISH_WAIT_S."""
        if not self._off.is_set():
            try:
                self._queue.put(("finish", (summary, files)), timeout=1.0)
            except queue.Full:
                pass
        self._thread.join(FINISH_WAIT_S)
        if self._thread.is_alive() and not self._off.is_set():
            self._off.set()
            self._warn(f"it did not take the end of the run within {FINISH_WAIT_S:g} s: left behind")

    def _send(self) -> None:
        try:
            self.backend = backend = self.make_backend()
            for kind, value in self._items():
                if kind == "start":
                    backend.start(*value)
                elif kind == "rows":
                    backend.log(value)
                    self.sent_rows += len(value)
                else:
                    backend.finish(*value)
                    return
        except Exception as e:  # noqa: BLE001 - any client's failure: the run goes on without its tracker
            first = (str(e).strip().splitlines() or [type(e).__name__])[0][:240]
            self._off.set()
            self._warn(f"{type(e).__name__}: {first}; the run goes on, metrics.jsonl has every row")

    def _items(self) -> Iterator[tuple[str, Any]]:
        """The queue's items, its rows gathered into batches of up to BATCH_ROWS."""
        while True:
            kind, value = self._queue.get()
            if kind != "row":
                yield kind, value
                if kind == "finish":
                    return
                continue
            rows = [value]
            pending = None
            while len(rows) < BATCH_ROWS:
                try:
                    more = self._queue.get_nowait()
                except queue.Empty:
                    break
                if more[0] != "row":
                    pending = more
                    break
                rows.append(more[1])
            yield "rows", rows
            if pending is not None:
                yield pending
                if pending[0] == "finish":
                    return

    def _warn(self, why: str) -> None:
        self.stream.write(f"\nqfleet: warning: tracking ({self.where}): {why}\n")
        self.stream.flush()


def open_tracker(
    kind: str, experiment: str, run_dir: Path, stream, config: dict[str, Any], name: str, tags: dict[str, str]
) -> Tracker | None:
    """A Tracker for run.tracking = kind (None for "none"); its client is made
    on the tracker's thread, and one that cannot be made is said once there."""
    if kind == "none":
        return None
    where = f"mlflow at {os.environ.get('MLFLOW_TRACKING_URI', '')}" if kind == "mlflow" else "wandb"
    return Tracker(lambda: backend_for(kind, run_dir, experiment), where, stream, name, flatten(config), tags)
