"""deploy/tracking's Tracker: every row reaches its backend in order, and a
backend that fails, hangs or lags never holds the run (said once, then off)."""

import io
import sys
import threading

import pytest

import deploy.tracking as tracking
from deploy.tracking import Tracker, TrackingError, check, flatten


class Recording:
    def __init__(self, fail_on: str | None = None, gate: threading.Event | None = None):
        self.calls: list[tuple[str, object]] = []
        self.fail_on, self.gate = fail_on, gate

    def _call(self, kind: str, value) -> None:
        if self.gate is not None:
            self.gate.wait(30)
        if kind == self.fail_on:
            raise ConnectionError("refused\nsecond line not shown")
        self.calls.append((kind, value))

    def start(self, name, params, tags):
        self._call("start", (name, params, tags))

    def log(self, rows):
        self._call("log", list(rows))

    def finish(self, summary, files):
        self._call("finish", (summary, files))


def rows(n: int) -> list[dict]:
    return [{"step": 10 * i, "time": 1000.0 + i, "charts/x": float(i)} for i in range(n)]


def test_flatten_names_every_leaf_by_its_dotted_path():
    config = {"learner": {"lr": 1e-3, "hidden": [64, 64]}, "env": {"id": "CartPole-v1", "kwargs": {}}}
    assert flatten(config) == {
        "learner.lr": 1e-3,
        "learner.hidden": [64, 64],
        "env.id": "CartPole-v1",
        "env.kwargs": {},
    }


def test_every_row_reaches_the_backend_in_order_in_batches_then_the_end():
    backend, stream = Recording(), io.StringIO()
    tracker = Tracker(lambda: backend, "fake at nowhere", stream, "run", {"a": 1}, {"t": "v"})
    for row in rows(450):
        tracker.log(row)
    tracker.finish({"status": "finished"}, [])
    kinds = [k for k, _ in backend.calls]
    assert kinds[0] == "start" and kinds[-1] == "finish" and set(kinds[1:-1]) == {"log"}
    sent = [row for k, batch in backend.calls if k == "log" for row in batch]
    assert sent == rows(450) and tracker.sent_rows == 450
    assert all(len(batch) <= tracking.BATCH_ROWS for k, batch in backend.calls if k == "log")
    assert backend.calls[0][1] == ("run", {"a": 1}, {"t": "v"}) and stream.getvalue() == ""


def test_a_backend_that_fails_is_said_once_and_the_rest_is_dropped():
    backend, stream = Recording(fail_on="log"), io.StringIO()
    tracker = Tracker(lambda: backend, "fake at nowhere", stream, "run", {}, {})
    for row in rows(10):
        tracker.log(row)
    tracker.finish({"status": "finished"}, [])
    for row in rows(10):  # after the failure: dropped at once
        tracker.log(row)
    lines = [line for line in stream.getvalue().splitlines() if line]
    assert lines == [
        "qfleet: warning: tracking (fake at nowhere): ConnectionError: refused; the run goes on, "
        "metrics.jsonl has every row"
    ]
    assert [k for k, _ in backend.calls] == ["start"]


def test_a_backend_that_hangs_holds_neither_the_rows_nor_the_end_past_its_wait(monkeypatch):
    monkeypatch.setattr(tracking, "FINISH_WAIT_S", 0.3)
    monkeypatch.setattr(tracking, "QUEUE_ROWS", 50)
    gate, stream = threading.Event(), io.StringIO()
    tracker = Tracker(lambda: Recording(gate=gate), "fake at nowhere", stream, "run", {}, {})
    for row in rows(200):  # the backend is stuck in start(): every log() returns, the excess is dropped
        tracker.log(row)
    tracker.finish({"status": "finished"}, [])  # returns after FINISH_WAIT_S
    gate.set()
    lines = [line for line in stream.getvalue().splitlines() if line]
    assert len(lines) == 2, lines
    assert "too slow: rows are dropped from here (metrics.jsonl has them all)" in lines[0]
    assert "did not take the end of the run within 0.3 s: left behind" in lines[1]


def test_a_tracker_that_cannot_work_here_is_refused_before_the_run(monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    check("none")
    with pytest.raises(TrackingError, match=r"run.tracking = 'mlflow' needs MLFLOW_TRACKING_URI"):
        check("mlflow")
    monkeypatch.setitem(sys.modules, "wandb", None)  # as if not installed
    with pytest.raises(TrackingError, match=r"needs the wandb package: pip install 'qfleet\[tracking\]'"):
        check("wandb")


def test_a_client_that_cannot_be_made_is_said_once_on_the_trackers_thread():
    def broken():
        raise ImportError("no module named mlflow.tracking")

    stream = io.StringIO()
    tracker = Tracker(broken, "mlflow at http://127.0.0.1:1", stream, "run", {}, {})  # returns at once
    tracker.log(rows(1)[0])
    tracker.finish({"status": "finished"}, [])
    assert [line for line in stream.getvalue().splitlines() if line] == [
        "qfleet: warning: tracking (mlflow at http://127.0.0.1:1): ImportError: no module named mlflow.tracking; "
        "the run goes on, metrics.jsonl has every row"
    ]
