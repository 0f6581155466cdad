"""Run checkpoints: what `qfleet resume RUN_DIR` continues from.

RUN_DIR/checkpoint/ holds learner-UPDATES.msgpack (both networks, Adam's
moments, the update count, torch's RNG) and run.msgpack (every collector's
counters and exploration RNG, the time already spent, the best evaluation,
and the name of its learner file), each written atomically. The learner file
is new each time and run.msgpack is written last, so a crash at any moment
leaves the previous complete checkpoint readable; older learner files are
removed only after that. The replay snapshots sit
beside them in RUN_DIR (replay-shard-J.msgpack), and the validated config in
RUN_DIR/config.json. Loading never runs code: msgpack with a checked schema.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from common import wire
from common.config import Config, ConfigError, from_dict
from common.files import write_atomic

RUN_KIND = "run_checkpoint"


class CheckpointError(ValueError):
    """A checkpoint that is missing, truncated, corrupted or from another run."""


@dataclass
class RunState:
    updates: int
    collectors: list[dict]  # Collector.progress() of each: env_steps, episodes, rng
    elapsed_s: float
    best_eval_return: float | None


def checkpoint_dir(run_dir: Path) -> Path:
    return Path(run_dir) / "checkpoint"


def write(run_dir: Path, learner_state: bytes, state: RunState) -> None:
    d = checkpoint_dir(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    learner_file = f"learner-{state.updates}.msgpack"
    write_atomic(d / learner_file, learner_state)
    body = {
        "learner_file": learner_file,
        "updates": state.updates,
        "collectors": state.collectors,
        "elapsed_s": state.elapsed_s,
        "best_eval_return": state.best_eval_return,
    }
    write_atomic(d / "run.msgpack", wire.encode(RUN_KIND, body))
    for old in d.glob("learner-*.msgpack"):
        if old.name != learner_file:
            old.unlink(missing_ok=True)


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no checkpoint here (was the run started with qfleet train?)") from None
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read ({e})") from None


def read(run_dir: Path, num_collectors: int) -> tuple[bytes, RunState]:
    """(learner state bytes, run state); raises CheckpointError naming the file."""
    d = checkpoint_dir(run_dir)
    path = d / "run.msgpack"
    try:
        body = wire.decode(_read(path), RUN_KIND)
        learner_file = wire.require(body, "learner_file", str, RUN_KIND)
        if "/" in learner_file or "\\" in learner_file or not learner_file.startswith("learner-"):
            raise wire.WireError(f"{RUN_KIND}.learner_file: {learner_file!r} is not a learner file name")
        updates = wire.require(body, "updates", int, RUN_KIND)
        collectors = wire.require(body, "collectors", list, RUN_KIND)
        elapsed = wire.require(body, "elapsed_s", (int, float), RUN_KIND)
        best = body.get("best_eval_return")
        for c in collectors:
            wire.require(c, "env_steps", int, f"{RUN_KIND}.collectors")
            wire.require(c, "episodes", int, f"{RUN_KIND}.collectors")
            rng = wire.require(c, "rng", str, f"{RUN_KIND}.collectors")
            if rng and not _is_rng_state(rng):
                raise wire.WireError(f"{RUN_KIND}.collectors.rng: not a numpy bit-generator state")
    except wire.WireError as e:
        raise CheckpointError(f"{path}: {e}") from None
    if len(collectors) != num_collectors:
        raise CheckpointError(f"{path}: holds {len(collectors)} collectors, the config has {num_collectors}")
    learner_path = d / learner_file
    learner_state = _read(learner_path)
    try:
        learner_updates = wire.require(wire.decode(learner_state, "learner_checkpoint"), "updates", int, "learner")
    except wire.WireError as e:
        raise CheckpointError(f"{learner_path}: {e}") from None
    if learner_updates != updates:
        raise CheckpointError(f"{learner_path}: at update {learner_updates}, but {path} says {updates} (an interrupted write?)")
    return learner_state, RunState(updates, collectors, float(elapsed), best if isinstance(best, (int, float)) else None)


def _is_rng_state(text: str) -> bool:
    try:
        state = json.loads(text)
    except ValueError:
        return False
    return isinstance(state, dict) and isinstance(state.get("bit_generator"), str) and isinstance(state.get("state"), dict)


def read_config(run_dir: Path) -> Config:
    path = Path(run_dir) / "config.json"
    try:
        return from_dict(json.loads(_read(path)))
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: not valid JSON ({e})") from None
    except ConfigError as e:
        raise CheckpointError(f"{path}: {e}") from None
