"""deploy/driver_eval.py: a failure in the driver's evaluation thread is reported, not lost."""

import pytest

from deploy.driver_eval import DriverEvaluator


class BrokenEvaluator:
    version = -1

    def run(self):
        raise ValueError("obs shape (3,) does not match the network's (4,)")

    def stop(self):
        pass

    def results(self):
        return []


def test_an_evaluation_thread_failure_is_raised_by_results():
    evaluator = DriverEvaluator(BrokenEvaluator(), newest_weights=lambda version: None)
    evaluator.start()
    evaluator._thread.join(5)
    with pytest.raises(RuntimeError, match=r"the evaluator failed: ValueError\(.obs shape"):
        evaluator.results()
    evaluator.stop()
