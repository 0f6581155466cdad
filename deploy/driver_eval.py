"""The Evaluator in a thread of the driver, fed by pulling the newest weights.

Evaluation is light (20 greedy episodes at most once per eval_period_s), so
the evaluator runs here instead of in an actor of its own: one Ray worker
process (about 100 MB) fewer. A driver cannot receive actor calls, so each
tick it asks the learner's host for the newest weights
(deploy/learner_host.py: `newest_weights`, which never waits on the learner)
instead of being pushed them like the collectors.
"""

from __future__ import annotations

import threading
from typing import Callable

from ray.exceptions import RayError

from actors.evaluator import Evaluator

JOIN_TIMEOUT_S = 5.0


class DriverEvaluator:
    def __init__(self, evaluator: Evaluator, newest_weights: Callable[[int], bytes | None]):
        self.evaluator, self._newest_weights = evaluator, newest_weights
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="qfleet-evaluator", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        try:
            self.evaluator.run()
        except BaseException as e:  # reported by results(), on the driver's own thread
            self._error = e

    def feed(self) -> None:
        """Hand the evaluator the learner's newest weights, if newer."""
        if self._error is not None:
            return
        try:
            payload = self._newest_weights(self.evaluator.version)
        except RayError as e:  # the learner died: results() reports it as a job failure
            self._error = e
            return
        if payload is not None:
            self.evaluator.set_weights(payload)

    def results(self) -> list[dict]:
        """Results since the last call; raises what stopped the evaluation thread."""
        if self._error is not None:
            raise RuntimeError(f"the evaluator failed: {self._error!r}") from self._error
        return self.evaluator.results()

    def stop(self) -> None:
        self.evaluator.stop()
        if self._thread.is_alive():
            self._thread.join(JOIN_TIMEOUT_S)
