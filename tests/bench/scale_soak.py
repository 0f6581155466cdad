"""A soak at Ape-X's scale: 64 collectors and 8 shards on the 3-node local
cluster, one of them SIGKILLed every 30 s, for 30 minutes.

    .venv/bin/python tests/bench/scale_soak.py [--minutes 30] [--collectors 64] [--shards 8]

The job is deploy/configs/cartpole-remote.toml (10 ms a step) with a target
out of reach, submitted by deploy/local-cluster.sh (a head and two worker
nodes on this machine: the learner on the head, collectors and shards on the
workers). Every 30 s a random collector or shard process is killed; every
10 s the RSS of every Ray actor process is sampled. At the end it checks, and
writes to docs/bench-results/scale_soak.json: the command's exit status and
that the job ended at its budget; each kill counted once in summary.json's
restarts; summary.json's env steps equal to the sum over its collectors;
each process's peak RSS against its RSS at minute 5 (processes that lived
from minute 5 to the end); a checkpoint that loads.
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tests.bench.common_bench import REMOTE_AS_FIRST_MEASURED, REPO, save  # noqa: E402

CONFIG = "deploy/configs/cartpole-remote.toml"
ROLES = {"ray::Collector": "collector", "ray::EvaluatingCollector": "collector", "ray::WireShard": "shard"}
KILL_EVERY_S = 30.0
SAMPLE_EVERY_S = 10.0
BASELINE_S = 300.0  # minute 5: start-up and the replay's filling are behind


def actor_processes() -> dict[int, str]:
    """pid -> "collector" / "shard" / "learner" / other ray:: names, over the whole machine (the cluster's)."""
    found = {}
    for p in psutil.process_iter(["pid", "cmdline"]):
        cmd = p.info["cmdline"] or []
        if cmd and cmd[0].startswith("ray::"):
            name = cmd[0].split()[0].split(".")[0]  # "ray::Collector.run()" while a method runs
            name = "ray::" + name.removeprefix("ray::").split(":")[-1]  # a named actor: "ray::qfleet-shard-3:WireShard"
            found[p.info["pid"]] = ROLES.get(name, name.removeprefix("ray::"))
    return found


def memory_samples(now: float) -> list[dict]:
    """Each actor process's RSS now: {"t", "pid", "role", "rss_mb"} (one gone meanwhile is left out)."""
    samples = []
    for pid, role in actor_processes().items():
        try:
            rss = psutil.Process(pid).memory_info().rss / 2**20
        except psutil.Error:
            continue
        samples.append({"t": round(now, 1), "pid": pid, "role": role, "rss_mb": round(rss, 1)})
    return samples


def kill_one(rng: random.Random, kills: dict[str, int]) -> None:
    """SIGKILL one actor of a role `kills` counts, drawn by rng, and count it (none there: nothing)."""
    victims = [(pid, role) for pid, role in actor_processes().items() if role in kills]
    if victims:
        pid, role = rng.choice(victims)
        try:
            psutil.Process(pid).send_signal(signal.SIGKILL)
            kills[role] += 1
        except psutil.Error:
            pass


def memory_growth(samples: list[dict], took: float) -> list[dict]:
    """Per process alive from minute 5 to the end: its RSS at minute 5 and its peak since. A process that
    took another role after minute 5 (one of Ray's idle pool workers given a restarted actor) is measured
    from its first sample in its last role (`since_s`), as that role's process: its growth on taking the
    role is the actor's size, not a leak."""
    by_pid: dict[int, list[dict]] = {}
    for s in samples:
        by_pid.setdefault(s["pid"], []).append(s)
    growth = []
    for pid, rows in by_pid.items():
        base = [r for r in rows if r["t"] >= BASELINE_S]
        if not base or rows[-1]["t"] < took - 3 * SAMPLE_EVERY_S or rows[0]["t"] > BASELINE_S:
            continue  # not alive from minute 5 to the end (killed, or a restart's successor)
        last = base[-1]["role"]
        since = next(i for i, r in enumerate(base) if all(later["role"] == last for later in base[i:]))
        growth.append(
            {
                "pid": pid,
                "role": last,
                "role_at_5_min": base[0]["role"],
                "since_s": base[since]["t"],
                "at_5_min_mb": base[since]["rss_mb"],
                "peak_mb": max(r["rss_mb"] for r in base[since:]),
            }
        )
    return growth


def watch(proc: subprocess.Popen, run: Path, start: float, wall_s: float, rng: random.Random):
    """Until the job's command ends: every actor's memory each SAMPLE_EVERY_S, and once its metrics exist a
    collector or shard SIGKILLed each KILL_EVERY_S (not in its last minute). Returns (the kills by role,
    the samples, when the first kill was due)."""
    kills = {"collector": 0, "shard": 0}
    samples: list[dict] = []  # {"t", "pid", "role", "rss_mb"}
    first_kill_at = next_kill = next_sample = None
    while proc.poll() is None:
        now = time.time() - start
        if next_sample is None or now >= next_sample:
            samples += memory_samples(now)
            next_sample = now + SAMPLE_EVERY_S
        if (run / "metrics.jsonl").exists() and next_kill is None:
            first_kill_at = next_kill = now + KILL_EVERY_S
        if next_kill is not None and now >= next_kill and now < wall_s - 60:
            kill_one(rng, kills)
            next_kill = now + KILL_EVERY_S
        time.sleep(1.0)
    return kills, samples, first_kill_at


def job_overrides(args: argparse.Namespace, wall_s: float) -> list[str]:
    """The --set of the job: the topology asked for, CPU shares that fit the two worker nodes, no end but wall_s."""
    worker_cpus = 4.0  # two worker nodes of 2 logical CPUs (deploy/local-cluster.sh)
    share = round(worker_cpus / (args.collectors + args.shards) * 0.9, 3)
    return [
        f"actors.num_collectors={args.collectors}",
        f"replay.num_shards={args.shards}",
        *REMOTE_AS_FIRST_MEASURED,  # as the soak was measured (a kill takes one collector's process)
        "run.target_return=1e9",
        "run.max_env_steps=1000000000000",
        f"run.max_wall_s={wall_s}",
        f"placement.collector_num_cpus={share}",
        f"placement.shard_num_cpus={share}",
        "placement.collector_resources={collector_node = 0.2}",  # each worker node has 8 of it: 64 x 0.2 fit two
        "placement.learner_resources={head_node = 1}",
    ]


def checkpoint_loads(run: Path, collectors: int) -> dict:
    """Whether the run's checkpoint reads back after all the kills (and its updates), or why not."""
    from deploy.rundir import checkpoint

    try:
        _, state = checkpoint.read(run, collectors)
        return {"loads": True, "updates": state.updates}
    except Exception as e:  # noqa: BLE001 - reported, not raised: the soak's other figures still count
        return {"loads": False, "error": repr(e)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--collectors", type=int, default=64)
    parser.add_argument("--shards", type=int, default=8)
    args = parser.parse_args()
    wall_s = 60.0 * args.minutes
    sets = job_overrides(args, wall_s)
    rng = random.Random(30)
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        cmd = ["bash", "deploy/local-cluster.sh", CONFIG, *[a for s in sets for a in ("--set", s)], "--out", str(run)]
        log = open(Path(tmp) / "cluster.log", "w")  # noqa: SIM115 - the child writes it until it ends
        start = time.time()
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        kills, samples, first_kill_at = watch(proc, run, start, wall_s, rng)
        took = time.time() - start
        log.close()
        summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
        loads = checkpoint_loads(run, args.collectors)
        tail = (Path(tmp) / "cluster.log").read_text()[-3000:]
    growth = memory_growth(samples, took)
    collectors = summary.get("collectors", [])
    restarts = {
        "collector": sum(c.get("restarts", 0) for c in collectors),
        "shard": sum(s.get("restarts", 0) for s in summary.get("shards", [])),
    }
    worst = max((g["peak_mb"] / g["at_5_min_mb"] for g in growth if g["role"] == g["role_at_5_min"]), default=None)
    changed = [g for g in growth if g["role"] != g["role_at_5_min"]]
    worst_changed = max((g["peak_mb"] / g["at_5_min_mb"] for g in changed), default=None)
    result = {
        "minutes": args.minutes,
        "collectors": args.collectors,
        "shards": args.shards,
        "command_exit": proc.returncode,
        "command_s": round(took, 1),
        "first_kill_s": first_kill_at,
        "stop_reason": summary.get("stop_reason"),
        "kills": kills,
        "restarts_in_summary": restarts,
        "each_kill_counted_once": restarts == kills,
        "env_steps": summary.get("env_steps"),
        "sum_of_collector_env_steps": sum(c.get("env_steps", 0) for c in collectors),
        "learner_updates": summary.get("learner_updates"),
        "checkpoint": loads,
        "processes_alive_from_minute_5": len(growth),
        "worst_peak_over_minute_5": round(worst, 3) if worst else None,  # processes in one role from minute 5
        "took_a_role_after_minute_5": len(changed),
        "worst_peak_since_taking_it": round(worst_changed, 3) if worst_changed else None,
        "memory": growth,
        "log_tail": tail,
    }
    path = save("scale_soak", result)
    print(json.dumps({k: v for k, v in result.items() if k not in ("memory", "log_tail")}, indent=1))
    print(f"-> {path}")


if __name__ == "__main__":
    main()
