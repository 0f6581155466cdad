"""deploy/job/ray/eval_host.py: collector 0 evaluates the weights it is sent, and reports a failed evaluation."""

import time

import numpy as np
import pytest

from common import wire
from common.config import ActorsConfig, EnvConfig
from common.nets import NetSpec
from deploy.job.ray.eval_host import EvaluatingCollector, EvaluationFailed

SPEC = NetSpec(input_shape=(4,), num_actions=2, hidden=(8,))


def arrays(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {k: rng.normal(size=s).astype(np.float32) for k, s in SPEC.shapes().items()}


def collector(**evaluation) -> EvaluatingCollector:
    evaluation = {"episodes": 3, "epsilon": 0.0, "seed": 5, "period_s": 0.0, "exact": None, **evaluation}
    return EvaluatingCollector(
        EnvConfig(id="CartPole-v1"), ActorsConfig(envs_per_collector=2, chunk_size=32), SPEC, 0, 1, "none", evaluation
    )


def results_within(c: EvaluatingCollector, seconds: float) -> list[dict]:
    deadline, out = time.monotonic() + seconds, []
    while not out and time.monotonic() < deadline:
        out = c.eval_results()
        time.sleep(0.01)
    return out


def test_the_weights_it_is_sent_are_evaluated_and_collected_with():
    c = collector()
    try:
        c.set_weights(wire.encode_weights(7, arrays(0)))
        results = results_within(c, 10)
        assert results and results[0]["policy_version"] == 7
        assert 1 <= results[0]["mean_return"] <= 500 and results[0]["started"] <= results[0]["time"]
        assert len(c.collect()) == 32 and c.version == 7  # the collector acts with them too
        c.set_weights(wire.encode_weights(9, arrays(1)))
        assert [r["policy_version"] for r in results_within(c, 10)] == [9]
    finally:
        c.stop()


def test_a_failed_evaluation_is_raised_to_whoever_asks():
    c = collector()
    try:
        c.evaluator.set_weights(b"not a weights document")  # its thread decodes it, and fails
        deadline = time.monotonic() + 10
        while c._eval_thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        with pytest.raises(EvaluationFailed, match="WireError"):
            c.eval_results()
    finally:
        c.stop()


def test_stop_ends_the_evaluation_thread():
    c = collector()
    c.stop()
    c._eval_thread.join(5)
    assert not c._eval_thread.is_alive()
