"""The job's configuration: typed sections, TOML files, `--set` overrides. More: docs/modules.md."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import re
import tomllib
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.errors import RefusedInput
from common.files import UnsafeFile, read_bounded


class ConfigError(RefusedInput):
    """A configuration value that cannot be used; the message names the key."""


Check = Callable[[Any], "str | None"]


def _opt(default: Any, doc: str, check: Check | None = None) -> Any:
    return field(default=default, metadata={"doc": doc, "check": check})


def _opt_list(default: list, doc: str, check: Check | None = None) -> Any:
    return field(default_factory=lambda: list(default), metadata={"doc": doc, "check": check})


def _opt_dict(doc: str) -> Any:
    return field(default_factory=dict, metadata={"doc": doc, "check": None})


def positive(v: float) -> str | None:
    return None if v > 0 else "must be > 0"


def non_negative(v: float) -> str | None:
    return None if v >= 0 else "must be >= 0"


def unit_interval(v: float) -> str | None:
    return None if 0.0 <= v <= 1.0 else "must be in [0, 1]"


def open_unit(v: float) -> str | None:
    return None if 0.0 < v <= 1.0 else "must be in (0, 1]"


def between(lo: float, hi: float) -> Check:
    """lo <= v <= hi: sizes and counts get an upper bound too, so a typo such
    as capacity = 1000000000000 is refused here, not after Ray started."""

    def check(v: float) -> str | None:
        return None if lo <= v <= hi else f"must be in [{lo:,}, {hi:,}]"

    return check


def one_of(*choices: str) -> Check:
    def check(v: str) -> str | None:
        return None if v in choices else f"must be one of {', '.join(map(repr, choices))}"

    return check


def _short(value: Any) -> str:
    """A value as an error line shows it: its repr, cut at 80 characters (a list of 20,000 layers is one line)."""
    text = repr(value)
    return text if len(text) <= 80 else f"{text[:77]}..."


MAX_LAYERS = 64  # a deeper MLP head is a typo; 20,000 layers once ran 3x its budget before a first progress line


def all_positive(v: list) -> str | None:
    if not v or any(not 0 < h <= 65_536 for h in v):
        return "must be a non-empty list of integers in [1, 65,536]"
    if len(v) > MAX_LAYERS:
        return f"must have at most {MAX_LAYERS} layers (got {len(v):,})"
    return None


@dataclass
class EnvConfig:
    id: str = _opt(
        "CartPole-v1",
        "Gymnasium id (Discrete actions, Box observations), or pkg.module:Name-v0 (importing pkg.module "
        "registers it), or pkg.module:EnvClass",
    )
    kwargs: dict = _opt_dict(
        "extra keyword arguments for gymnasium.make (a TOML table; for Atari ids, AtariVectorEnv's)"
    )
    frame_stack: int = _opt(
        1, "image envs: frames stacked into one observation (4 for Atari); each is stored once", between(1, 16)
    )
    image_layout: str = _opt(
        "auto", "image envs: 'hwc', 'chw', or 'auto' (the short axis is the channels)", one_of("auto", "hwc", "chw")
    )


@dataclass
class ActorsConfig:
    num_collectors: int = _opt(1, "collector actors", between(1, 4096))
    envs_per_collector: int = _opt(16, "env copies stepped together by one collector", between(1, 4096))
    collectors_per_process: int = _opt(
        1,
        "collectors sharing one Ray actor process, each loop a thread of its own (--local ignores it): for envs "
        "whose steps wait (a remote simulator), where starting a process (about 0.8 s of a core) costs more than "
        "the collector's work; an env whose steps compute wants 1 (the threads share one GIL)",
        between(1, 256),
    )
    n_step: int = _opt(5, "n of the n-step return", between(1, 1000))
    gamma: float = _opt(0.99, "discount factor", unit_interval)
    epsilon_schedule: str = _opt(
        "apex",
        "'apex' (fixed eps_i = eps^(1 + alpha*i/(N-1))) or 'linear' (decay)",
        one_of("apex", "linear"),
    )
    apex_epsilon: float = _opt(
        0.4, "Ape-X base epsilon (each env copy of each collector is one Ape-X actor)", unit_interval
    )
    apex_alpha: float = _opt(7.0, "Ape-X exponent spread", between(0, 100))
    linear_start: float = _opt(1.0, "linear schedule: starting epsilon", unit_interval)
    linear_end: float = _opt(0.02, "linear schedule: final epsilon", unit_interval)
    linear_decay_steps: int = _opt(
        10_000, "linear schedule: env steps of one collector (all its copies) to decay over", between(1, 10**12)
    )
    chunk_size: int = _opt(
        6144, "transitions per insert call (a Ray call costs ~0.6 ms CPU a side: keep it large)", between(1, 10**7)
    )
    max_inflight_inserts: int = _opt(2, "insert calls a collector may have in flight", between(1, 64))
    chunk_bytes: int = _opt(
        900_000,
        "at most this many bytes per insert call (images: a chunk holds fewer transitions; under 1 MiB it "
        "travels inline in the call)",
        between(1_000, 1 << 30),
    )
    clip_rewards: bool = _opt(
        False, "train on sign(reward) (Atari's DQN setting); evaluations report the env's own return"
    )


@dataclass
class ReplayConfig:
    num_shards: int = _opt(1, "replay shard actors", between(1, 1024))
    capacity: int = _opt(
        100_000,
        "total transitions kept, split evenly across shards (checked against the machine's memory)",
        between(1, 2**40),
    )
    prioritized: bool = _opt(True, "proportional prioritized replay (else uniform)")
    alpha: float = _opt(0.6, "priority exponent", unit_interval)
    beta: float = _opt(0.4, "importance-weight exponent", unit_interval)
    priority_eps: float = _opt(1e-3, "added to |TD error| so no item gets zero priority", open_unit)
    min_size: int = _opt(2_048, "total transitions stored before sampling starts", between(1, 2**40))
    samples_per_insert: float = _opt(
        2.0, "rate limiter: sampled items per inserted item (0 disables it)", between(0, 10_000)
    )
    compression: str = _opt(
        "none",
        "image frames on the wire and in replay: 'none' or 'lz4' (compressed once by the collector)",
        one_of("none", "lz4"),
    )
    rate_tolerance: int = _opt(
        16_384,
        "rate limiter: how far (in sampled items) either side may run ahead; at least "
        "(chunk_size * samples_per_insert + batch_size * batches_per_call) / 2",
        between(1, 10**13),
    )


@dataclass
class LearnerConfig:
    lr: float = _opt(2.3e-3, "Adam learning rate", open_unit)
    lr_schedule: str = _opt(
        "constant", "'constant', or 'linear' decay to lr_final over lr_decay_updates", one_of("constant", "linear")
    )
    lr_final: float = _opt(1e-5, "linear schedule: the learning rate it ends at", open_unit)
    lr_decay_updates: int = _opt(20_000, "linear schedule: updates to decay over", between(1, 10**12))
    batch_size: int = _opt(256, "minibatch size", between(1, 65_536))
    network: str = _opt(
        "auto",
        "'mlp', 'nature_cnn', 'small_cnn', or 'auto' (an MLP for vectors; the Nature CNN for images of 36 "
        "pixels a side and more, else the small CNN)",
        one_of("auto", "mlp", "nature_cnn", "small_cnn"),
    )
    hidden: list = _opt_list([128, 128], "dense layer widths (after the conv layers of a CNN)", all_positive)
    dueling: bool = _opt(False, "dueling head (value + advantage streams)")
    quantiles: int = _opt(
        0,
        "QR-DQN (Dabney et al. 2018): quantiles of the return learned per action, with the quantile Huber loss "
        "(huber_delta is its kappa); acting uses their mean. 0: expected-value DQN",
        between(0, 256),
    )
    atoms: int = _opt(
        0,
        "C51 (Bellemare et al. 2017): atoms of each action's return distribution, evenly on [v_min, v_max], "
        "learned by the cross-entropy with the projected target; acting uses its mean. 0: off (51 in the paper)",
        lambda v: None if v == 0 or 2 <= v <= 1024 else "must be 0 (off) or in [2, 1,024]",
    )
    v_min: float = _opt(-10.0, "C51: the support's lowest return (returns below it count as it)", between(-1e9, 1e9))
    v_max: float = _opt(10.0, "C51: the support's highest return", between(-1e9, 1e9))
    noisy: bool = _opt(
        False,
        "noisy dense layers (NoisyNet, Fortunato et al. 2018, factorised Gaussian): exploration learned in the "
        "weights; collectors act with fresh noise each step, evaluation and export without (set the actors' "
        "epsilon low: linear_start = linear_end = 0, as Rainbow does)",
    )
    double_dqn: bool = _opt(True, "select the bootstrap action with the online net")
    bootstrap_epsilon: float = _opt(
        0.0,
        "the epsilon of the epsilon-greedy policy whose value the bootstrap takes: 0 is DQN's max; e.g. 0.1 (expected "
        "SARSA) learns the values of acting at the epsilon a run is scored at (run.eval_epsilon); not with QR-DQN",
        between(0.0, 1.0),
    )
    huber_delta: float = _opt(1.0, "Huber loss threshold", between(1e-9, 1e9))
    max_grad_norm: float = _opt(10.0, "gradient norm clip", between(1e-9, 1e9))
    target_period: int = _opt(10, "updates between target-network updates", between(1, 10**9))
    target_tau: float = _opt(1.0, "target update factor (1.0 = hard copy, < 1 = Polyak)", open_unit)
    publish_period: int = _opt(20, "updates between weight broadcasts to collectors", between(1, 10**9))
    batches_per_call: int = _opt(8, "minibatches fetched per sample call to a shard", between(1, 1024))
    prefetch: int = _opt(4, "sample calls kept in flight", between(1, 64))
    device: str = _opt(
        "cpu",
        "'cpu', 'cuda', or 'auto' (cuda where the learner's process sees a GPU, else cpu)",
        one_of("cpu", "cuda", "auto"),
    )
    num_threads: int = _opt(
        1,
        "CPU threads of the learner's torch ops (a conv net's large batches gain from 2 on 2 cores; an MLP's do not)",
        between(1, 256),
    )
    parallel_bootstrap: bool = _opt(
        False,
        "autograd updates (conv nets, C51, QR): the next batch's bootstrap (the passes over its next_obs) runs in a "
        "second thread beside this batch's update, on the second core (double DQN's action choice then uses "
        "parameters one update older); not with learner.noisy",
    )
    num_gpus: float = _opt(
        0.0,
        "GPUs a learner actor reserves on a Ray cluster (device 'cuda' reserves at least 1; 'auto' uses one if reserved)",
        between(0, 64),
    )


@dataclass
class RunConfig:
    seed: int = _opt(0, "run seed; every component's seed derives from it", between(0, 2**32 - 1))
    max_env_steps: int = _opt(
        2_000_000, "stop after this many env steps (in total, across resumes)", between(1, 10**15)
    )
    max_wall_s: float = _opt(600.0, "stop after this many seconds (in total, across resumes)", between(1e-3, 1e9))
    target_return: float = _opt(475.0, "solved when the eval mean (at run.eval_epsilon) reaches this")
    stop_on_target: bool = _opt(
        True, "stop once solved (false: train on to the budget; summary.json still says when it was solved)"
    )
    target_q_error: float = _opt(
        0.05,
        "envs with an exact model: solved when q_error is below this and the greedy policy is optimal",
        between(1e-12, 1e12),
    )
    eval_episodes: int = _opt(20, "episodes per screening evaluation", between(1, 10_000))
    confirm_episodes: int = _opt(
        100,
        "fresh episodes of a confirming evaluation, run on the same version when a screening one reaches the target: "
        "the run is solved only if it reaches the target too (0: the screening evaluation decides)",
        between(0, 100_000),
    )
    eval_epsilon: float = _opt(
        0.0,
        "epsilon of the measure the run is judged by: its screening and confirming evaluations, the solve criterion "
        "and the kept best policy play at it (0: greedy; the MinAtar paper scores at 0.1). Above 0 each "
        "confirmation also plays its episodes greedily, reported beside",
        unit_interval,
    )
    confirm_best: bool = _opt(
        False,
        "also confirm a screening below the target when it beats the kept policy's score, so the best policy a run "
        "keeps is chosen on confirm_episodes fresh episodes, not on the luckiest screening (a run that trains to its "
        "budget and keeps what scores: the MinAtar configs); one confirmation each time a screening beats it",
    )
    eval_period_s: float = _opt(1.0, "seconds at least between evaluations", between(0, 1e9))
    eval_concurrency: int = _opt(
        1,
        "evaluations of successive versions in flight at once, each in a thread of collector 0's process: for an "
        "env whose steps wait (a remote simulator), where a screening lasts its episodes' length in waits and the "
        "newest version would wait behind it; an env whose steps compute wants 1",
        between(1, 64),
    )
    early_confirmation: bool = _opt(
        False,
        "play each screening's confirmation beside it, kept only if the screening reaches the target: on an env "
        "whose steps wait, a solve is confirmed one episode's length sooner, for confirm_episodes more env steps "
        "every screening",
    )
    local_eval_every: int = _opt(500, "--local mode: learner updates between evaluations", between(1, 10**12))
    checkpoint_period_s: float = _opt(60.0, "seconds between checkpoints (and one at the end)", between(1e-3, 1e9))
    snapshot_period_s: float = _opt(
        30.0, "seconds between replay snapshots (a restarted shard reloads its latest)", between(1e-3, 1e9)
    )
    progress_period_s: float = _opt(1.0, "seconds between progress reports", between(1e-3, 1e9))
    keep_replay_snapshots: bool = _opt(
        False,
        "keep the replay snapshots (one file per shard) of a finished run (solved or at its budget: it "
        "cannot be resumed); an interrupted or failed run keeps them for qfleet resume",
    )
    storage_grace_s: float = _opt(
        60.0,
        "a run directory on an object store: seconds the store may stay out of reach before the run stops "
        "(its checkpoint and summary kept in a local copy, named on the terminal)",
        between(5, 1e6),
    )
    tracking: str = _opt(
        "none",
        "an experiment tracker that gets the run's params, metrics, summary and best policy beside metrics.jsonl: "
        "'mlflow' (its server from MLFLOW_TRACKING_URI) or 'wandb' (offline unless WANDB_API_KEY or WANDB_MODE say); "
        "one that is down never stops the run (the `tracking` extra)",
        one_of("none", "mlflow", "wandb"),
    )
    tracking_experiment: str = _opt("qfleet", "the MLflow experiment or W&B project the run is filed under")
    stall_s: float = _opt(
        30.0,
        "seconds a collector or shard may go without answering (a collector's env inside one step() that long "
        "counts) before the progress line names it; at three times as long it is restarted, and one that stays "
        "silent that long again fails the run",
        between(1, 1e6),
    )


def resource_table(v: dict) -> str | None:
    """Custom Ray resources: names other than CPU/GPU (they have their own keys), positive amounts."""
    for name, amount in v.items():
        if name in ("CPU", "GPU", "memory", "object_store_memory") or not name:
            return f"{name!r} is not a custom resource (use the num_cpus / num_gpus keys)"
        if isinstance(amount, bool) or not isinstance(amount, (int, float)) or not 0 < amount < 1e12:
            return f"resource {name!r}: the amount must be a number > 0"
    return None


_STRATEGY = ("DEFAULT", "SPREAD", "PACK")


@dataclass
class PlacementConfig:
    """Where each role runs (deploy/job/ray/placement.py reads it; docs/scaling.md says why the defaults)."""

    mode: str = _opt(
        "auto",
        "'pack' (collectors and shards on one node sharing pack_cpus), 'spread' (each role its own CPUs, "
        "placed by its strategy), or 'auto' (pack when Ray reports one node with CPUs, spread when several)",
        one_of("auto", "pack", "spread"),
    )
    pack_cpus: float = _opt(
        1.0, "pack: logical CPUs all collectors and shards share (the learner has its own)", between(0.001, 4096)
    )
    autoscaling: bool = _opt(
        False,
        "true: a demand no node meets now (a GPU, a custom resource) is left to the cluster's autoscaler instead of refused",
    )
    collector_num_cpus: float = _opt(1.0, "spread: CPUs each collector reserves", between(0, 4096))
    collector_num_gpus: float = _opt(0.0, "GPUs each collector reserves", between(0, 64))
    collector_resources: dict = field(
        default_factory=dict,
        metadata={"doc": "custom resources each collector needs, e.g. {collector_node = 1}", "check": resource_table},
    )
    collector_strategy: str = _opt(
        "SPREAD",
        "spread: 'SPREAD' (across the nodes that fit), 'DEFAULT' (Ray's), 'PACK' (all on one node)",
        one_of(*_STRATEGY),
    )
    shard_num_cpus: float = _opt(1.0, "spread: CPUs each replay shard reserves", between(0, 4096))
    shard_num_gpus: float = _opt(0.0, "GPUs each replay shard reserves", between(0, 64))
    shard_resources: dict = field(
        default_factory=dict, metadata={"doc": "custom resources each replay shard needs", "check": resource_table}
    )
    shard_strategy: str = _opt(
        "PER_NODE",
        "spread: 'PER_NODE' (Ape-X: one shard on each node that can run collectors, round-robin), "
        "'SPREAD', 'DEFAULT', 'PACK'",
        one_of(*_STRATEGY, "PER_NODE"),
    )
    learner_num_cpus: float = _opt(
        1.0, "CPUs a learner actor reserves (on a cluster; its GPUs: learner.num_gpus)", between(0, 4096)
    )
    learner_resources: dict = field(
        default_factory=dict,
        metadata={"doc": "custom resources a learner actor needs, e.g. {learner_node = 1}", "check": resource_table},
    )
    learner_strategy: str = _opt(
        "DEFAULT", "spread: 'DEFAULT', 'SPREAD' or 'PACK' (pinned to the first node that fits)", one_of(*_STRATEGY)
    )
    evaluator_num_cpus: float = _opt(
        0.0, "CPUs for the evaluator, a thread of collector 0's process: added to its request", between(0, 4096)
    )
    evaluator_num_gpus: float = _opt(0.0, "GPUs for the evaluator: added to collector 0's request", between(0, 64))
    evaluator_resources: dict = field(
        default_factory=dict,
        metadata={"doc": "custom resources for the evaluator: added to collector 0's request", "check": resource_table},
    )


@dataclass
class Config:
    env: EnvConfig = field(default_factory=EnvConfig)
    actors: ActorsConfig = field(default_factory=ActorsConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    run: RunConfig = field(default_factory=RunConfig)
    placement: PlacementConfig = field(default_factory=PlacementConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


_SECTION_TYPES = typing.get_type_hints(Config)


def _field_types(section_cls: type) -> dict[str, Any]:
    return typing.get_type_hints(section_cls)


def _coerce(key: str, value: Any, expected: Any) -> Any:
    """Return `value` as `expected` (int widens to float), or raise naming the key."""
    ok: bool
    if expected is bool:
        ok = isinstance(value, bool)
    elif expected is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif expected is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if ok:
            value = float(value)
            if not math.isfinite(value):
                raise ConfigError(f"{key}: must be a finite number, got {value!r}")
    elif expected is str:
        ok = isinstance(value, str)
    elif expected is list:
        ok = isinstance(value, list) and all(isinstance(x, int) and not isinstance(x, bool) for x in value)
    elif expected is dict:
        ok = isinstance(value, dict) and all(isinstance(v, (bool, int, float, str)) for v in value.values())
    else:  # pragma: no cover - every field type is listed above
        raise TypeError(expected)
    if not ok:
        shown = {list: "list of integers", dict: "table of scalars"}.get(expected, expected.__name__)
        raise ConfigError(f"{key}: expected {shown}, got {_short(value)}")
    return value


def _check_names(data: Any, where: str = "") -> None:
    """Refuse a document that is not a table of known sections of known keys; `where` (a file) prefixes the error."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}config: expected a table of sections")
    for name, values in data.items():
        if name not in _SECTION_TYPES:
            raise ConfigError(f"{where}{name}: unknown section (known: {', '.join(_SECTION_TYPES)})")
        if not isinstance(values, dict):
            raise ConfigError(f"{where}{name}: expected a table, got {values!r}")
        types = _field_types(_SECTION_TYPES[name])
        for key in values:
            if key not in types:
                raise ConfigError(f"{where}{name}.{key}: unknown key (known in [{name}]: {', '.join(types)})")


def from_dict(data: dict) -> Config:
    """Build a validated Config from nested dicts (a parsed TOML document)."""
    _check_names(data)
    sections = {}
    for name, section_cls in _SECTION_TYPES.items():
        values = dict(data.get(name, {}))
        types = _field_types(section_cls)
        kwargs = {}
        for f in dataclasses.fields(section_cls):
            if f.name not in values:
                continue
            dotted = f"{name}.{f.name}"
            value = _coerce(dotted, values[f.name], types[f.name])
            kwargs[f.name] = value
        section = section_cls(**kwargs)
        for f in dataclasses.fields(section_cls):
            check = f.metadata.get("check")
            problem = check(getattr(section, f.name)) if check else None
            if problem:
                raise ConfigError(f"{name}.{f.name}: {problem}, got {_short(getattr(section, f.name))}")
        sections[name] = section
    config = Config(**sections)
    _check_cross_field(config)
    return config


def _check_cross_field(config: Config) -> None:
    r = config.replay
    if r.capacity < r.num_shards:
        raise ConfigError(f"replay.capacity: must be at least replay.num_shards ({r.num_shards}), got {r.capacity}")
    if -(-r.min_size // r.num_shards) > r.capacity // r.num_shards:
        raise ConfigError(
            f"replay.min_size: each shard needs min_size / num_shards items but holds capacity / num_shards "
            f"({r.capacity // r.num_shards}); must be at most {r.capacity // r.num_shards * r.num_shards}, got {r.min_size}"
        )
    if config.learner.batch_size > r.min_size // r.num_shards:
        raise ConfigError(
            f"learner.batch_size: must be at most replay.min_size / replay.num_shards "
            f"({r.min_size // r.num_shards}), got {config.learner.batch_size}"
        )
    needed = min_rate_tolerance(config)
    if r.samples_per_insert > 0 and r.rate_tolerance < needed:
        raise ConfigError(
            f"replay.rate_tolerance: must be at least (actors.chunk_size * replay.samples_per_insert + "
            f"learner.batch_size * learner.batches_per_call) / 2 = {needed} (else collectors and learner can both "
            f"wait on the rate limiter for ever), got {r.rate_tolerance}"
        )
    a = config.actors
    if a.epsilon_schedule == "linear" and a.linear_end > a.linear_start:
        raise ConfigError(f"actors.linear_end: must be <= actors.linear_start ({a.linear_start}), got {a.linear_end}")
    if config.run.confirm_best and config.run.confirm_episodes == 0:
        raise ConfigError("run.confirm_best: needs confirmations to choose on (run.confirm_episodes > 0), got 0")
    l = config.learner
    if l.atoms and l.quantiles:
        raise ConfigError(
            f"learner.atoms: a head is QR-DQN's quantiles (learner.quantiles = {l.quantiles}) or C51's atoms, not both"
        )
    if l.bootstrap_epsilon > 0 and l.quantiles > 0:
        raise ConfigError(
            "learner.bootstrap_epsilon: not with learner.quantiles (a mixture of the actions' quantiles is not "
            "N quantiles; C51's categorical head mixes exactly)"
        )
    if l.parallel_bootstrap and l.noisy:
        raise ConfigError(
            "learner.parallel_bootstrap: not with learner.noisy (the bootstrap ahead would read noise the update redraws)"
        )
    if l.atoms and not l.v_min < l.v_max:
        raise ConfigError(f"learner.v_max: must be > learner.v_min ({l.v_min}), got {l.v_max}")


def min_rate_tolerance(config: Config) -> int:
    """The smallest samples-per-insert window in which an insert (one chunk)
    or a sample (one request) is always allowed (replay/limiter.py): both
    sides check the deficit after their request, so the window must hold one
    of each, i.e. 2 * tolerance >= chunk * spi + request."""
    chunk = config.actors.chunk_size * config.replay.samples_per_insert
    request = config.learner.batch_size * config.learner.batches_per_call
    return math.ceil((chunk + request) / 2)


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse `section.key=value`; the value is TOML, or a bare string when it is not."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    dotted, raw = text.split("=", 1)
    path = dotted.strip().split(".")
    if len(path) < 2 or not all(path):
        raise ConfigError(f"--set {text!r}: the key must look like section.key")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word such as CartPole-v1
    return path, value


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Return a copy of `data` with each `section.key=value` applied."""
    merged = copy.deepcopy(data)
    for text in overrides:
        path, value = parse_override(text)
        if path[0] not in _SECTION_TYPES:
            raise ConfigError(f"{'.'.join(path)}: unknown section {path[0]!r} (known: {', '.join(_SECTION_TYPES)})")
        node = merged
        for part in path[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"{'.'.join(path)}: {part} is not a table")
            node = child
        node[path[-1]] = value
    return merged


# No config is near this; a larger file is not one (and is not read whole).
MAX_CONFIG_BYTES = 1 << 20


def load(path: str | Path | None, overrides: Sequence[str] = ()) -> Config:
    """Read a TOML file and what it includes (or defaults when None), apply overrides, validate."""
    return from_dict(apply_overrides(read_document(path) if path is not None else {}, list(overrides)))


# A config names at most one base, which may name its own: past this many files the chain is a tangle.
MAX_INCLUDE_DEPTH = 4
INCLUDE = "include"


def read_document(path: str | Path) -> dict:
    """The document a config file means: its own keys over those of the file its top-level
    `include = "base.toml"` names (a path relative to it), table by table, recursively. Each
    file's sections and keys are checked against the schema on their own, so an unknown key
    names the file it is in; values are checked once merged, by from_dict."""
    return _read_chain(Path(path), ())


def _read_chain(path: Path, includers: tuple[Path, ...]) -> dict:
    where = f"{path}: " if not includers else f"{path} (included by {includers[-1]}): "
    data = _read_toml(path, where)
    include = data.pop(INCLUDE, None)
    _check_names(data, where)
    if include is None:
        return data
    if not isinstance(include, str) or not include.strip():
        raise ConfigError(
            f"{where}include: expected the path of a TOML file (relative to this one), got {_short(include)}"
        )
    base = path.parent / include
    chain = (*includers, path)
    if base.resolve() in {p.resolve() for p in chain}:
        raise ConfigError(f"{where}include = {include!r}: a cycle ({' -> '.join(map(str, (*chain, base)))})")
    if len(chain) >= MAX_INCLUDE_DEPTH:
        raise ConfigError(
            f"{where}include = {include!r}: includes nest at most {MAX_INCLUDE_DEPTH} files deep "
            f"({' -> '.join(map(str, (*chain, base)))})"
        )
    return merged(_read_chain(base, chain), data)


def merged(base: dict, over: dict) -> dict:
    """`over`'s keys over `base`'s: a table in both is merged key by key (as --set does), anything else replaced."""
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merged(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _read_toml(p: Path, where: str) -> dict:
    """One TOML file, bounded, each way of not being one a ConfigError naming it (`where`)."""
    try:
        return tomllib.loads(read_bounded(p, MAX_CONFIG_BYTES, "a config").decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{where}config file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{where}is a directory, not a config file") from None
    except UnsafeFile as e:
        raise ConfigError(f"{where}{e}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{where}not a text file (expected UTF-8 TOML)") from None
    except OSError as e:
        raise ConfigError(f"{where}cannot read ({e.strerror or e})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{where}not valid TOML ({e})") from None
    except RecursionError:
        raise ConfigError(f"{where}not a config file (nested too deeply)") from None


def describe() -> list[tuple[str, str, Any, str]]:
    """(key, type, default, doc) for every field: the README's reference table."""
    rows = []
    defaults = Config()
    for name, section_cls in _SECTION_TYPES.items():
        types = _field_types(section_cls)
        for f in dataclasses.fields(section_cls):
            rows.append(
                (
                    f"{name}.{f.name}",
                    types[f.name].__name__,
                    getattr(getattr(defaults, name), f.name),
                    f.metadata["doc"],
                )
            )
    return rows


def reference_table() -> str:
    """The README's configuration table, in markdown."""
    lines = ["| key | type | default | meaning |", "|---|---|---|---|"]
    lines += [f"| `{key}` | {typ} | `{default!r}` | {doc} |" for key, typ, default, doc in describe()]
    return "\n".join(lines)


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def to_toml(config: Config) -> str:
    """Every key of `config` as TOML, section by section in the schema's order: what load() reads
    back to an equal Config (a merged config shown whole: `qfleet train --print-config`)."""
    parts = []
    for name, values in config.to_dict().items():
        parts.append(f"[{name}]\n" + "".join(f"{_toml_key(k)} = {_toml_value(v)}\n" for k, v in values.items()))
    return "\n".join(parts)


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.fullmatch(key) else _toml_string(key)


def _toml_string(text: str) -> str:
    # JSON's escapes are TOML's; DEL is a control character TOML refuses raw and JSON leaves.
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml_value(value: Any) -> str:
    """A value of a config field: bool, int, float (finite: the schema refuses others), str, list of ints, table."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"no TOML form for {type(value).__name__}")  # pragma: no cover - the schema has no other type
