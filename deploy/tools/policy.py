"""A run's saved policy, loaded to be played: its best policy (best-policy.msgpack)
or, with `latest`, its latest checkpoint's network (common.envs.make_copies makes the copies it plays on)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from actors.policy import epsilon_greedy
from common import wire
from common.config import Config
from common.errors import RefusedInput
from common.nets import NetSpec, WeightsError, check_weights
from common.spaces import ObsSpec
from deploy.rundir import best_policy, checkpoint
from deploy.rundir.checkpoint import CheckpointError
from deploy.rundir.layout import CONFIG_FILE
from deploy.tools.runs import not_a_run


@dataclass
class SavedPolicy:
    """The online network of a checkpoint, and the run it belongs to."""

    run_dir: Path
    source: Path  # the learner file read
    config: Config
    obs: ObsSpec
    spec: NetSpec
    weights: dict[str, np.ndarray]
    updates: int
    what: str = "latest checkpoint"  # or "best policy (confirmed)" and the others of _how_chosen


def _resolve(path: Path) -> tuple[Path, Path | None]:
    """(run directory, the learner file asked for or None for the latest)."""
    if path.is_dir():
        if os.path.lexists(path / CONFIG_FILE):
            return path, None
        if os.path.lexists(path / "run.msgpack"):
            return path.parent, None  # RUN_DIR/checkpoint/
        # runs/ or a sweep's directory given for one of its runs; else no run at all
        raise CheckpointError(not_a_run(path) or f"{path}: not a run directory (no {CONFIG_FILE})")
    if not path.exists():
        raise CheckpointError(f"{path}: no such file or directory")
    if path.name == "run.msgpack":
        return path.parent.parent, None
    if checkpoint.LEARNER_FILE.fullmatch(path.name):
        return path.parent.parent, path
    raise CheckpointError(f"{path}: not a run directory or a checkpoint file (run.msgpack, learner-N.msgpack)")


def load_policy(path: str | Path, latest: bool = False) -> SavedPolicy:
    """The run's config, env spaces, network and saved online weights: those
    of the run's best policy (deploy/rundir/best_policy.py) where it has one, unless
    `latest` or a checkpoint file is asked for; else its latest checkpoint's.
    CheckpointError (or EnvError) in one line for anything that does not fit."""
    from common.specs import env_info, net_spec

    run_dir, learner_file = _resolve(Path(path))
    config = checkpoint.read_config(run_dir)
    checkpoint_asked = learner_file is not None or Path(path).resolve() != run_dir.resolve()  # checkpoint/, run.msgpack
    if not (latest or checkpoint_asked) and best_policy.path_of(run_dir).exists():
        return _load_best(run_dir, config)
    if learner_file is None:
        state, _ = checkpoint.read(run_dir, config.actors.num_collectors)
    else:
        state = checkpoint.read_file(learner_file)
    info = env_info(config)
    spec = net_spec(config, info)
    try:
        body = wire.decode(state, checkpoint.LEARNER_KIND)
        updates = wire.require(body, "updates", int, checkpoint.LEARNER_KIND)
        if learner_file is None:  # the one run.msgpack names: checkpoint.write names it by its update count
            learner_file = checkpoint.checkpoint_dir(run_dir) / f"learner-{updates}.msgpack"
        online = wire.require(body, "online", dict, checkpoint.LEARNER_KIND)
        for name, value in online.items():
            wire.check_weight_array(f"{checkpoint.LEARNER_KIND}.online.{name}", value)
        check_weights(spec, online)
    except (wire.WireError, WeightsError) as e:
        raise CheckpointError(f"{learner_file or checkpoint.checkpoint_dir(run_dir)}: {e}") from None
    return SavedPolicy(run_dir, learner_file, config, info.obs, spec, online, updates)


def _how_chosen(record: dict) -> str:
    """What the kept policy's evaluations said: it solved on its confirmation; or (run.confirm_best) it was
    kept on a confirmation below the target; or it is the best screening, never confirmed."""
    if record["confirmed"]:
        return "confirmed"
    confirmation = record.get("confirmation")
    if confirmation:
        return f"confirmed below the target: {confirmation['mean_return']:.2f} on {confirmation['episodes']} episodes"
    return "not confirmed"


def _load_best(run_dir: Path, config: Config) -> SavedPolicy:
    from common.specs import env_info, net_spec

    path = best_policy.path_of(run_dir)
    try:
        record, online = best_policy.read(run_dir)
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read ({e})") from None
    info = env_info(config)
    spec = net_spec(config, info)
    try:
        check_weights(spec, online)
    except WeightsError as e:
        raise CheckpointError(f"{path}: {e}") from None
    what = f"best policy ({_how_chosen(record)})"
    return SavedPolicy(run_dir, path, config, info.obs, spec, online, record["policy_version"], what)


class ObservationError(RefusedInput):
    """Observations a policy cannot act on (shape, dtype, size); the message says which, in one line."""


MAX_BATCH = 4096  # observations in one call: a larger batch is a mistake, not a workload (and bounds a server's memory)


class Policy:
    """A saved policy to act with, on NumPy: `q_values(obs)` and `act(obs, epsilon)`.

    `obs` is one observation or a batch of them, as the network takes them:
    a vector env's observation (D,) or (B, D), a Discrete env's index or (B,)
    indices, an image env's stacked frames (stack * C, H, W) or (B, stack * C,
    H, W). A single observation gives a single answer, a batch a batch. A
    noisy network acts with its means (as greedy evaluation and export do)."""

    def __init__(self, saved: SavedPolicy, seed: int | None = None):
        from common.nets import make_inference

        self.saved = saved
        self.obs = saved.obs
        self.num_actions = saved.spec.num_actions
        self.version = saved.updates  # the learner update count the weights come from
        self._q = make_inference(saved.spec, saved.weights)
        self._rng = np.random.default_rng(seed)

    def __repr__(self) -> str:
        return f"Policy({self.saved.config.env.id!r}, {self.saved.what}, version {self.version})"

    def batch(self, obs) -> tuple[np.ndarray, bool]:
        """(the network's input batch, whether `obs` was one observation); ObservationError names what is wrong."""
        spec = self.obs
        try:
            x = np.asarray(obs)
        except (ValueError, TypeError) as e:  # ragged nested lists
            raise ObservationError(f"observations are not an array ({e})") from None
        if x.dtype == object or not (np.issubdtype(x.dtype, np.number) or x.dtype == np.bool_):
            raise ObservationError(f"observations must be numbers, got dtype {x.dtype}")
        shape = () if spec.one_hot else spec.obs_shape  # one Discrete observation is an index
        single = x.shape == shape
        if single:
            x = x[None]
        if x.shape[1:] != shape:
            batched = "(B, " + ", ".join(map(str, shape)) + ")"
            raise ObservationError(f"observations of shape {tuple(x.shape)}: this policy takes {shape} or {batched}")
        if not 1 <= len(x) <= MAX_BATCH:
            raise ObservationError(f"a batch of {len(x)} observations: 1 to {MAX_BATCH} in one call")
        if np.issubdtype(x.dtype, np.floating) and not np.isfinite(x).all():
            raise ObservationError("observations hold NaN or infinity")
        if spec.one_hot:
            try:
                return spec.to_frames(x), single
            except ValueError as e:  # an index outside Discrete(n)
                raise ObservationError(str(e)) from None
        return np.ascontiguousarray(x, dtype=np.float32 if not spec.is_image else x.dtype), single

    def q_values(self, obs) -> np.ndarray:
        """Q per action: (A,) for one observation, (B, A) for a batch."""
        q, single = self._q_of(obs)
        return q[0] if single else q

    def act(self, obs, epsilon: float = 0.0):
        """argmax Q, each action replaced with probability epsilon by a
        uniform one: an int for one observation, an int array (B,) for a batch."""
        if not 0.0 <= epsilon <= 1.0:
            raise ObservationError(f"epsilon {epsilon}: must be in [0, 1]")
        q, single = self._q_of(obs)
        actions = epsilon_greedy(q, epsilon, self._rng)
        return int(actions[0]) if single else actions

    def q_of_input(self, x: np.ndarray) -> np.ndarray:
        """Q (B, A) of a batch already in the network's form (what batch() returns): the forward
        pass alone, for a caller that checked its observations once already (qfleet serve)."""
        return np.asarray(self._q(x), dtype=np.float32)

    def _q_of(self, obs) -> tuple[np.ndarray, bool]:
        x, single = self.batch(obs)
        return self.q_of_input(x), single
