"""Shared helpers of the benchmarks: run a job as its own process, sample its memory."""

from __future__ import annotations

import json
import platform
import statistics
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np
import psutil

from common.batch import TransitionBatch
from deploy.job.monitor import process_tree_memory_mb

REPO = Path(__file__).resolve().parents[2]
RESULTS = REPO / "docs" / "bench-results"
# deploy/configs/cartpole-remote.toml as its 2 ms scaling rows and its soak were measured: a process a collector,
# chunks of 2,048, one evaluation at a time, no early confirmation (the config has moved past them since).
REMOTE_AS_FIRST_MEASURED = [
    "actors.collectors_per_process=1",
    "actors.chunk_size=2048",
    "run.eval_concurrency=1",
    "run.early_confirmation=false",
]
DEFAULT_CONFIG = REPO / "deploy" / "configs" / "cartpole.toml"


def minatar_config(game: str) -> Path:
    """deploy/configs/minatar-GAME.toml."""
    return REPO / "deploy" / "configs" / f"minatar-{game}.toml"


def default_job(seconds: float):
    """(--seconds, config, env info, net spec) of a benchmark of the default config."""
    import argparse

    from common.config import load
    from common.specs import env_info, net_spec

    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=seconds, help="length of each timed phase")
    args = parser.parse_args()
    config = load(DEFAULT_CONFIG)
    info = env_info(config)
    return args.seconds, config, info, net_spec(config, info)


def random_chunk(rng: np.random.Generator, size: int, obs_shape: tuple[int, ...]) -> TransitionBatch:
    return TransitionBatch(
        obs=rng.random((size, *obs_shape), dtype=np.float32),
        action=rng.integers(0, 2, size),
        reward=rng.random(size, dtype=np.float32),
        next_obs=rng.random((size, *obs_shape), dtype=np.float32),
        discount=np.full(size, 0.97, np.float32),
        priority=rng.random(size, dtype=np.float32) + 0.1,
        policy_version=np.zeros(size, np.int64),
    )


def filled_shard(config, obs_shape: tuple[int, ...], items: int, chunk: int = 1024):
    """A WireShard actor holding `items` random transitions (needs a Ray session)."""
    import ray

    from common import wire
    from replay.wire_shard import WireShard

    shard = ray.remote(WireShard).options(num_cpus=0.5, enable_task_events=False).remote(config, obs_shape, 0)
    rng = np.random.default_rng(0)
    ray.get(
        [
            shard.insert.remote(wire.encode_batch(random_chunk(rng, chunk, obs_shape)), chunk)
            for _ in range(items // chunk)
        ]
    )
    return shard


def run_job(
    out_dir: Path, overrides: list[str], sample_every_s: float = 0.0, config: str | None = None
) -> tuple[dict, list]:
    """`qfleet train` in a child process; returns (summary, [(t, rss_mb, pss_mb), ...])."""
    cmd = [sys.executable, "-m", "deploy.cli", "train", *([config] if config else []), "--out", str(out_dir)]
    for o in overrides:
        cmd += ["--set", o]
    start = time.time()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    samples, next_sample = [], sample_every_s  # the first after start-up
    while proc.poll() is None:
        now = time.time() - start
        if sample_every_s and now >= next_sample:
            rss, pss = process_tree_memory_mb(proc.pid)
            samples.append((round(now, 1), round(rss, 1), round(pss, 1)))
            next_sample += sample_every_s
        time.sleep(0.2)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}")
    return json.loads((out_dir / "summary.json").read_text()), samples


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    versions = {}
    for package in ("torch", "ray", "gymnasium", "numpy", "msgpack", "stable-baselines3"):
        try:
            versions[package] = version(package)
        except PackageNotFoundError:
            versions[package] = None
    return {
        "date": date.today().isoformat(),
        "cpu": cpu_model(),
        "cores": psutil.cpu_count(),
        "memory_gb": round(psutil.virtual_memory().total / 2**30, 1),
        "python": platform.python_version(),
        **versions,
    }


def median_solved(values: list[float | None]) -> float | None:
    """Median of per-run figures where None (an unsolved run) counts as more
    than any solved one; None when the median run itself is unsolved."""
    median = statistics.median(float("inf") if v is None else v for v in values)
    return None if median == float("inf") else median


def median_time(runs: list[dict], key: str = "time_to_solve_s") -> float | None:
    """Median of the runs' `key` time; an unsolved run counts as slower than any solved one."""
    return median_solved([r[key] if r["solved"] else None for r in runs])


def ratio(qfleet_s: float | None, peer_s: float | None) -> float | None:
    """qfleet's median over its peer's (lower is better); None where either side's median run is unsolved."""
    return round(qfleet_s / peer_s, 3) if qfleet_s and peer_s else None


def job_figures(seed: int, summary: dict, *more: str) -> dict:
    """What every side-by-side reports of a qfleet run from its summary.json, then the summary's `more` keys."""
    keys = ("solved", "time_to_solve_s", "env_steps", "learner_updates", *more)
    return {"seed": seed, **{k: summary[k] for k in keys}}


def last_json_line(cmd: list[str]) -> dict:
    """Runs a peer's process (`cmd`) to its end and returns the JSON line it printed last."""
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def seeds_arg(default: tuple[int, ...] = (0, 1, 2)) -> list[int]:
    """The --seeds of a side-by-side bench's command line, run in turn."""
    import argparse

    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, nargs="+", default=list(default))
    return parser.parse_args().seeds


def side_by_side(seeds, qfleet_run, peer_name: str, peer_run, label: tuple = (), before_each=None):
    """For each seed in turn, qfleet's run and then its peer's, each printed as it ends (without its evals);
    returns (qfleet's runs, the peer's runs)."""
    qfleet, peer = [], []
    for seed in seeds:
        for name, run, runs in (("qfleet", qfleet_run, qfleet), (peer_name, peer_run, peer)):
            if before_each:
                before_each()
            runs.append(run(seed))
            print(*label, name, {k: v for k, v in runs[-1].items() if k != "evals"}, flush=True)
    return qfleet, peer


def head_to_head(qfleet: list[dict], peer_name: str, peer: list[dict], key: str = "time_to_solve_s") -> dict:
    """Both sides' runs, their median `key` times and the ratio of the medians."""
    q, p = median_time(qfleet, key), median_time(peer, key)
    return {
        "qfleet_runs": qfleet,
        f"{peer_name}_runs": peer,
        "qfleet_median_s": q,
        f"{peer_name}_median_s": p,
        "ratio": ratio(q, p),
    }


def save(name: str, result: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps({"machine": machine(), **result}, indent=2) + "\n")
    return path
