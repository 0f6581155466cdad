"""Learner updates/s in a full 2-core MinAtar job, the config as it is against variants, with each process's CPU share.

    python tests/bench/minatar_updates.py [--game asterix seaquest ...] [--minutes 3]
                                          [--variant NAME KEY=VALUE[,KEY=VALUE...]] ...

For each game, in turn: its config as it is (deploy/configs/minatar-GAME.toml:
batch 128, the game's CNN), then each variant (the config with the variant's
overrides), then the config as it is again, each `qfleet train` a process of
its own with `--set run.max_wall_s=60*MINUTES`. Each job reports its steady
updates/s and env steps/s (from the first progress row past 1,000 updates to
the last: replay's fill is not the learner's rate), the learner's own time per
update (timers/update_ms, the median of its rows), how often the rate limiter
held the learner (learner_waits) and the collectors (refused inserts), and CPU
seconds per second by process role (psutil, every second: the driver, which
hosts the learner thread, collector 0 with the evaluator, the shard, Ray).
A variant's ratio is its updates/s over the mean of the two runs of the
config around it (this machine drifts by tens of percent over minutes).

Variants by default: `serial-bootstrap` (learner.parallel_bootstrap=false:
the bootstrap in the update's own thread, as before the configs took it)
and `threads-2` (that, with learner.num_threads=2: torch's two intra-op
threads for every op). Each game's result records the config's own
learner.parallel_bootstrap and num_threads, as they were when it ran.

Results: docs/bench-results/minatar_updates.json (merged game by game).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from common.config import load  # noqa: E402
from tests.bench.common_bench import REPO, RESULTS, machine, minatar_config  # noqa: E402
from tests.bench.job_cpu import last_value, median_of, metrics_rows, rates_between, train_sampled  # noqa: E402

OUT = RESULTS / "minatar_updates.json"
GAMES = sorted(p.stem.removeprefix("minatar-") for p in (REPO / "deploy" / "configs").glob("minatar-*.toml"))
DEFAULT_VARIANTS = {
    "serial-bootstrap": ["learner.parallel_bootstrap=false"],
    "threads-2": ["learner.parallel_bootstrap=false", "learner.num_threads=2"],
}
STEADY_FROM_UPDATES = 1_000


def steady(rows: list[dict]) -> dict:
    """Updates/s and env steps/s from the first progress row past STEADY_FROM_UPDATES updates to the last."""
    rates = rates_between(rows, lambda r: r["charts/learner_updates"] >= STEADY_FROM_UPDATES)
    if rates is None:
        return {"updates_per_s": None, "env_steps_per_s": None}
    steps, updates, dt = rates
    return {"updates_per_s": round(updates, 1), "env_steps_per_s": round(steps, 1), "window_s": round(dt, 1)}


def one_job(game: str, overrides: list[str], minutes: float) -> dict:
    config = minatar_config(game)
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        start = time.time()
        sampler = train_sampled(config, [*overrides, f"run.max_wall_s={60 * minutes}"], run, Path(tmp) / "err.log")
        command_s = time.time() - start
        rows = metrics_rows(run)
        summary = json.loads((run / "summary.json").read_text())
    return {
        "overrides": overrides,
        **steady(rows),
        "updates": summary["learner_updates"],
        "update_ms": median_of(rows, "timers/update_ms"),
        "sample_ms": median_of(rows, "timers/sample_ms"),
        "learner_waits": last_value(rows, "replay/learner_waits"),
        "refused_inserts": last_value(rows, "replay/refused_inserts"),
        "cpu_share": sampler.shares(command_s),
        "command_s": round(command_s, 1),
    }


def describe(name: str, job: dict) -> str:
    cpu = ", ".join(f"{role} {share:.2f}" for role, share in job["cpu_share"].items())
    return (
        f"  {name:16s} {job['updates_per_s']} updates/s, {job['env_steps_per_s']} env steps/s, "
        f"update {job['update_ms']} ms; CPU: {cpu}"
    )


def bench_game(game: str, variants: dict[str, list[str]], minutes: float) -> dict:
    print(f"== {game}: {minutes:g} minutes a job", flush=True)
    baselines = [one_job(game, [], minutes)]
    print(describe("config", baselines[0]), flush=True)
    results = {}
    for name, overrides in variants.items():
        job = one_job(game, overrides, minutes)
        print(describe(name, job), flush=True)
        results[name] = job
    baselines.append(one_job(game, [], minutes))
    print(describe("config again", baselines[1]), flush=True)
    base = statistics.mean(b["updates_per_s"] for b in baselines)
    for name, job in results.items():
        job["ratio"] = round(job["updates_per_s"] / base, 3)
        print(f"  {name}: {job['ratio']:.2f}x the config's updates/s", flush=True)
    learner = load(minatar_config(game)).learner
    return {
        "minutes": minutes,
        "config_learner": {"parallel_bootstrap": learner.parallel_bootstrap, "num_threads": learner.num_threads},
        "config": baselines,
        "variants": results,
    }


def parse_variants(pairs: list[list[str]] | None) -> dict[str, list[str]]:
    if not pairs:
        return DEFAULT_VARIANTS
    return {name: overrides.split(",") for name, overrides in pairs}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--game", nargs="+", choices=GAMES, default=["asterix", "seaquest"])
    parser.add_argument("--minutes", type=float, default=3.0, help="wall clock of each job (default 3)")
    parser.add_argument("--variant", nargs=2, action="append", metavar=("NAME", "KEY=VALUE[,KEY=VALUE]"))
    args = parser.parse_args()
    variants = parse_variants(args.variant)
    result = json.loads(OUT.read_text()) if OUT.exists() else {"games": {}}
    for game in args.game:
        result["games"][game] = bench_game(game, variants, args.minutes)
        result["machine"] = machine()
        OUT.write_text(json.dumps(result, indent=1) + "\n")
    print(f"-> {OUT}")


if __name__ == "__main__":
    main()
