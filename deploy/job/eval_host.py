"""Collector 0 of a job also evaluates: `EvaluatingCollector`.

The Evaluator (20 greedy episodes of the newest weights, at most once per
run.eval_period_s) runs in a thread of collector 0's process, fed the same
weights payloads the collector is sent. Why there:
- not in the driver: the driver's process hosts the learner (deploy/
  learner_host.py), and a full evaluation (about 50-100 ms of NumPy and env
  steps when episodes last 500 steps) held its GIL away from the learner's
  updates (about 10% fewer updates per second late in a run);
- not in an actor of its own: one Ray worker process is about 100 MB;
- a collector waits on the rate limiter much of the time, so its process has
  the spare CPU, and it already holds the env, NumPy inference and a weights
  inbox.

    collector = ray.remote(EvaluatingCollector).remote(env, actors, spec, 0, seed, compression, evaluation)
    # evaluation: Evaluator's other arguments (episodes, epsilon, seed, period_s, exact)
    collector.eval_results.remote()   # results since the last call; raises if the evaluation failed
"""

from __future__ import annotations

from actors.collector import Collector
from actors.evaluator import Evaluator
from deploy.job.threads import WatchedThread


class EvaluationFailed(RuntimeError):
    """The evaluation thread stopped with an error (its repr is the message)."""


class EvaluatingCollector(Collector):
    def __init__(self, env, config, spec, index: int, seed: int, compression: str, evaluation: dict):
        super().__init__(env, config, spec, index, seed, compression)
        self.evaluator = Evaluator(env, spec, **evaluation)
        self._eval_thread = WatchedThread(self.evaluator.run, name="qfleet-evaluator")
        self._eval_thread.start()

    def set_weights(self, payload: bytes) -> None:
        super().set_weights(payload)
        self.evaluator.set_weights(payload)

    def rewind_weights(self) -> None:
        super().rewind_weights()
        self.evaluator.rewind_weights()

    def eval_results(self) -> list[dict]:
        if self._eval_thread.error is not None:
            raise EvaluationFailed(repr(self._eval_thread.error))
        return self.evaluator.results()

    def stop(self) -> None:
        super().stop()
        self.evaluator.stop()
