"""The Evaluator in a thread of the driver, fed by pulling the newest weights.

Evaluation is light (20 greedy episodes at most once per eval_period_s) and
the driver mostly sleeps between polls, so the evaluator runs here instead of
in an actor of its own: one Ray worker process (about 100 MB) fewer. A driver
cannot receive actor calls, so it asks the learner for the newest weights each
tick instead of being pushed them like the collectors.
"""

from __future__ import annotations

import threading

import ray
from ray.exceptions import RayError

from actors.evaluator import Evaluator

JOIN_TIMEOUT_S = 5.0


class DriverEvaluator:
    def __init__(self, evaluator: Evaluator, learner):
        self.evaluator, self.learner = evaluator, learner
        self._asked = None  # the latest_weights call in flight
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
        """Hand the evaluator the learner's newest weights, if newer. Waits only
        for the weights object once the learner has named it (a local fetch)."""
        if self._error is not None:
            return
        if self._asked is None:
            self._asked = self.learner.latest_weights.remote(self.evaluator.version)
            return
        if not ray.wait([self._asked], timeout=0)[0]:
            return
        try:
            refs, self._asked = ray.get(self._asked), None
            if refs:
                self.evaluator.set_weights(ray.get(refs[0]))
        except RayError as e:  # the learner died: results() reports it as a job failure
            self._error = e

    def results(self) -> list[dict]:
        """Results since the last call; raises what stopped the evaluation thread."""
        if self._error is not None:
            raise RuntimeError(f"the evaluator failed: {self._error!r}") from self._error
        return self.evaluator.results()

    def stop(self) -> None:
        self.evaluator.stop()
        if self._thread.is_alive():
            self._thread.join(JOIN_TIMEOUT_S)
