"""qfleet from Python: train, read, act with and evaluate runs.

    import qfleet

    run = qfleet.train("deploy/configs/cartpole.toml", overrides=["run.seed=1"], out="runs/one")
    run.summary["time_to_solve_s"]
    policy = run.policy()
    policy.act(obs)                       # an action per observation, greedy unless epsilon says
    qfleet.evaluate(run, episodes=100)    # .mean, .returns, ...

The same code as the `qfleet` command runs behind each call (train is
`qfleet train`, evaluate `qfleet eval`), with its refusals raised as
exceptions that carry the command's one line. This package is
deploy/qfleet/ in the source tree (pyproject.toml maps it; its modules
import each other relatively, as the installed `qfleet` has no deploy.qfleet);
docs/python.md walks through it.
"""

from __future__ import annotations

from common.config import Config, ConfigError
from common.errors import RefusedInput
from deploy.tools.policy import ObservationError, Policy

from .api import Evaluation, Interrupted, RunFailed, evaluate, load_config, train
from .runs import Run

__all__ = [
    "Config",
    "ConfigError",
    "Evaluation",
    "Interrupted",
    "ObservationError",
    "Policy",
    "RefusedInput",
    "Run",
    "RunFailed",
    "evaluate",
    "load_config",
    "train",
]
