"""Collector 0 of a job also evaluates: `EvaluatingCollector`. More: docs/modules.md."""

from __future__ import annotations

from actors.collector import Collector
from actors.evaluator import Evaluator
from deploy.job.process.threads import WatchedThread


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
