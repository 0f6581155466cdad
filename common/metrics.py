"""One logging interface: namespaced scalars to JSON lines and TensorBoard. More: docs/modules.md."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from common.files import open_append


class MetricsLogger:
    """Scalars as JSON lines at `jsonl_path` and, where tensorboard is installed
    and `tb_dir` is given, as TensorBoard events there (the caller names both)."""

    def __init__(self, jsonl_path: str | Path, tb_dir: str | Path | None = None):
        Path(jsonl_path).parent.mkdir(parents=True, exist_ok=True)
        self._jsonl = open_append(jsonl_path)  # line-buffered; never through a link planted at that name
        self._tb = None
        if tb_dir is not None:
            try:
                from tensorboard.compat.proto import event_pb2, summary_pb2
                from tensorboard.summary.writer.event_file_writer import EventFileWriter
            except ImportError:
                pass
            else:
                self._tb = EventFileWriter(str(tb_dir), flush_secs=10)
                self._event_pb2, self._summary_pb2 = event_pb2, summary_pb2

    def log(self, step: int, scalars: dict[str, float], at: float | None = None) -> dict[str, float]:
        """One row at wall time `at` (default: now), returned as written; a row
        without scalars (the run's start) goes to the JSON lines only."""
        clean = {k: float(v) for k, v in scalars.items() if v is not None and math.isfinite(float(v))}
        row = {"step": int(step), "time": time.time() if at is None else at, **clean}
        self._jsonl.write(json.dumps(row) + "\n")
        if self._tb is not None and clean:
            values = [self._summary_pb2.Summary.Value(tag=k, simple_value=v) for k, v in clean.items()]
            event = self._event_pb2.Event(
                wall_time=time.time(), step=int(step), summary=self._summary_pb2.Summary(value=values)
            )
            self._tb.add_event(event)
        return row

    def close(self) -> None:
        self._jsonl.close()
        if self._tb is not None:
            self._tb.close()


class Timers:
    """Accumulated seconds and call counts per phase (RLlib-style timers).

    with timers.time("sample"): ...    then    timers.means_ms() -> {"timers/sample_ms": ...}
    """

    def __init__(self) -> None:
        self.total_s: dict[str, float] = {}
        self.count: dict[str, int] = {}

    @contextmanager
    def time(self, phase: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.total_s[phase] = self.total_s.get(phase, 0.0) + time.perf_counter() - start
            self.count[phase] = self.count.get(phase, 0) + 1

    def means_ms(self) -> dict[str, float]:
        # list(): stats() may run on another thread while a new phase is added.
        return {f"timers/{k}_ms": 1e3 * v / max(self.count.get(k, 1), 1) for k, v in list(self.total_s.items())}
