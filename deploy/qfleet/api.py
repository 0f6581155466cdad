"""qfleet.train, qfleet.evaluate, qfleet.load_config: the commands' own code, called from Python."""

from __future__ import annotations

import argparse
import io
import os
import sys
import time
from collections.abc import Sequence
from contextlib import nullcontext, redirect_stderr
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.config import Config, load
from common.errors import RefusedInput
from deploy.cli.spine import FAILED, INTERRUPTED, CommandError, raising

from .runs import Run


class RunFailed(RuntimeError):
    """A run that failed while it ran (summary.json says "failed"); `run` is where it was."""

    def __init__(self, message: str, run: Run | None = None):
        super().__init__(message)
        self.run = run


class Interrupted(KeyboardInterrupt):
    """A signal (Ctrl-C) before anything of the run could be kept."""


def load_config(path: str | os.PathLike[str] | None = None, overrides: Sequence[str] = ()) -> Config:
    """A config file (None: every default) with `section.key=value` overrides,
    validated as `qfleet train` validates it; ConfigError names the key."""
    return load(None if path is None else Path(path), list(overrides))


def train(
    config: str | os.PathLike[str] | Config | None = None,
    overrides: Sequence[str] = (),
    out: str | os.PathLike[str] | None = None,
    *,
    local: bool = False,
    address: str | None = None,
    force: bool = False,
    quiet: bool = False,
) -> Run:
    """Train until the config's target is confirmed or its budget is spent,
    as `qfleet train` does (the same code), and return the run.

    config: a TOML path, a Config (load_config), or None for CartPole-v1's
    shipped config; overrides: `section.key=value` strings; out: the run
    directory or an object store URI (default runs/ENV-TIMESTAMP); local: in
    this process, without Ray; address: a Ray cluster's (default RAY_ADDRESS,
    else an embedded local Ray); quiet: no progress line. Raises RefusedInput
    (ConfigError, ...) with the command's one line for what must change,
    RunFailed for a run that failed, Interrupted for a Ctrl-C before it
    began. A Ctrl-C during the run stops it with a checkpoint, as the command
    does: the run is returned, its summary's status "interrupted"."""
    from deploy.cli import train as train_cli
    from deploy.cli.main import build_parser

    argv = ["train"]
    if isinstance(config, (str, os.PathLike)):
        argv.append(os.fspath(config))
    for override in overrides:
        argv += ["--set", override]
    if local:
        argv.append("--local")
    if address:
        argv += ["--address", address]
    if force:
        argv.append("--force")
    args = build_parser().parse_args(argv)
    args.started = time.time()
    if isinstance(config, Config):
        args.config = config
    with raising():
        resolved = train_cli.config_of(args)  # refused here, before a run directory is named
    args.out = os.fspath(out) if out is not None else str(train_cli.default_out(resolved))
    with redirect_stderr(io.StringIO()) if quiet else nullcontext():
        status = _outcome(lambda: train_cli.train_main(args))
    run = Run(args.out)
    if status == FAILED:
        raise RunFailed(f"{args.out}: the run ended, but its store missed some of it (see its summary.json)", run)
    return run


def _outcome(command) -> int:
    """command()'s exit status, its refusals and failures raised with their one line."""
    try:
        with raising():
            return int(command())
    except CommandError as e:
        if e.status == INTERRUPTED:
            raise Interrupted(str(e)) from None
        if e.status == FAILED:
            raise RunFailed(str(e)) from None
        raise RefusedInput(str(e)) from None


@dataclass
class Evaluation:
    """Episodes of a saved policy (qfleet.evaluate): each one's return and
    length, and whether it was cut at the eval's step cap."""

    env_id: str
    policy: str  # which: "best policy (confirmed)", "latest checkpoint", ...
    policy_version: int
    epsilon: float
    seed: int
    returns: np.ndarray
    lengths: np.ndarray
    capped: np.ndarray
    seconds: float

    @property
    def mean(self) -> float:
        return float(self.returns.mean())

    @property
    def std(self) -> float:
        return float(self.returns.std())

    def __repr__(self) -> str:
        return (
            f"Evaluation({self.env_id!r}, {len(self.returns)} episodes at epsilon {self.epsilon:g}: "
            f"mean {self.mean:.2f} ± {self.std:.2f})"
        )


def evaluate(
    run: Run | str | os.PathLike[str],
    episodes: int = 100,
    epsilon: float | None = None,
    seed: int = 0,
    latest: bool = False,
    quiet: bool = True,
) -> Evaluation:
    """Play the run's best policy (or with `latest` its latest checkpoint's
    network) for `episodes` fresh episodes, seeded seed, seed + 1, ... as
    `qfleet eval` plays them; epsilon None is the run's own measure
    (run.eval_epsilon). quiet=False shows eval's progress line."""
    from deploy.cli.eval import _check_args
    from deploy.tools.evaluate import evaluate as play
    from deploy.tools.evaluate import run_epsilon
    from deploy.tools.policy import load_policy

    owned = not isinstance(run, Run)
    held = Run(run) if not isinstance(run, Run) else run
    try:
        problem = _check_args(argparse.Namespace(episodes=episodes, epsilon=epsilon, seed=seed, video_episodes=1))
        if problem:
            raise RefusedInput(problem)
        saved = load_policy(held.path, latest=latest)
        eps = epsilon if epsilon is not None else run_epsilon(saved)
        result = play(saved, episodes, eps, seed, stream=io.StringIO() if quiet else sys.stderr)
    finally:
        if owned:
            held.close()
    return Evaluation(
        saved.config.env.id,
        saved.what,
        saved.updates,
        result.epsilon,
        seed,
        result.returns,
        result.lengths,
        result.capped,
        result.seconds,
    )
