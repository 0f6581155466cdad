"""Ape-X's scaling, measured: time to a confirmed CartPole solve with 1 to 64
collectors when every env step waits off the CPU, as a remote simulator's does.

    .venv/bin/python tests/bench/scaling_bench.py [--latencies 2 10] [--collectors 1 2 4 8 16 32 64] [--seeds 0 1 2]

Each job is `qfleet train deploy/configs/cartpole-remote.toml` as its own
process, embedded (the default local Ray on these 2 cores), one after
another, with `actors.num_collectors=N`, one replay shard per 8 collectors
(shards are for memory long before CPU, docs/scaling.md) and
`env.kwargs.step_latency_ms` set. From each job: the time to the confirmed
solve (the command's start to the end of the solving confirmation, Ray's and
the actors' start-up included), the seconds to the first transition in
replay, the steady env steps/s and updates/s (between the first and last
metrics rows), the learner's starvation (`replay/learner_waits`, samples it
asked for and did not get) and saturation (`replay/refused_inserts`, chunks
the rate limiter held back), each process role's CPU share (psutil, sampled
every second), and the peak memory of the tree.

The knee is predicted from the same run's 1-collector jobs with
docs/scaling.md's model: a learner of U updates/s (1 / its measured update,
sample and priority times) at batch B and samples per insert S absorbs
U·B/S transitions/s, and one collector makes r steps/s (measured), so more
than U·B/S/r collectors only wait on the rate limiter; on 2 cores the CPU
every collector spends per step caps the count too. The measured knee is the
first count whose steady steps/s falls below 80% of linear from 1 collector.
Writes docs/bench-results/scaling.json and docs/scaling.png (the `plot`
extra).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tests.bench.common_bench import REMOTE_AS_FIRST_MEASURED, REPO, RESULTS, save  # noqa: E402
from tests.bench.job_cpu import last_value, median_of, metrics_rows, rates_between, train_sampled  # noqa: E402

CONFIG = REPO / "deploy" / "configs" / "cartpole-remote.toml"
OUT = RESULTS / "scaling.json"
PLOT = REPO / "docs" / "scaling.png"
COLLECTORS_PER_SHARD = 8
COLLECTING = ("collector 0 + evaluator", "collector hosts", "collectors")  # the roles whose CPU is the collectors'
# At 2 ms a step the bench runs the job as it was before collectors shared processes, evaluations overlapped and
# chunks shrank to 512 (the config's values are for its 10 ms, and were measured there only), so its rows compare
# with the ones before.
LATENCY_OVERRIDES = {2.0: REMOTE_AS_FIRST_MEASURED}
LINEAR = 0.8  # within 80% of linear: the bar


def steady_rates(rows: list[dict]) -> dict:
    """Env steps/s and updates/s between the first and the last progress rows that counted any steps."""
    rates = rates_between(rows, lambda r: r["step"] > 0)
    if rates is None:
        return {"steady_env_steps_per_s": None, "steady_updates_per_s": None}
    steps, updates, _ = rates
    return {"steady_env_steps_per_s": round(steps, 1), "steady_updates_per_s": round(updates, 1)}


def one_job(latency_ms: float, collectors: int, seed: int, budget_s: float) -> dict:
    shards = max(1, collectors // COLLECTORS_PER_SHARD)
    overrides = [
        f"actors.num_collectors={collectors}",
        f"replay.num_shards={shards}",
        f"env.kwargs.step_latency_ms={latency_ms}",
        f"run.seed={seed}",
        f"run.max_wall_s={budget_s}",
        *LATENCY_OVERRIDES.get(latency_ms, []),
    ]
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        start = time.time()
        sampler = train_sampled(CONFIG, overrides, run, Path(tmp) / "stderr.log")
        command_s = time.time() - start
        summary = json.loads((run / "summary.json").read_text())
        rows = metrics_rows(run)
    first_data = next((r["time"] for r in rows if r.get("replay/size", 0) > 0), None)
    # When the solving policy existed: the first progress row at its version's update count. From the first
    # transition to it is the learning the collectors speed up; the screening and the confirmation after it
    # (20 and 100 episodes, each as long as a step's latency makes it) are the same in every layout.
    version = ((summary.get("solve") or {}).get("screening") or {}).get("policy_version")
    policy_at = next(
        (r["time"] for r in rows if version is not None and r.get("charts/learner_updates", -1) >= version), None
    )
    # time_to_solve_s counts from the job's own start; the command's start-up (Ray, the actors) is added.
    job_started = rows[0]["time"] if rows else start
    return {
        "latency_ms": latency_ms,
        "collectors": collectors,
        "shards": shards,
        "seed": seed,
        "solved": summary["solved"],
        "time_to_solve_s": summary["time_to_solve_s"],
        "command_to_solve_s": (
            round(job_started - start + summary["time_to_solve_s"], 2) if summary["solved"] else None
        ),
        "first_transition_s": round(first_data - start, 2) if first_data else None,
        "learn_s": round(policy_at - first_data, 2) if policy_at and first_data else None,
        "command_s": round(command_s, 1),
        # summary.json counts a solved run's steps and updates at its solve.
        "solve_env_steps": summary["env_steps"] if summary["solved"] else None,
        "solve_updates": summary["learner_updates"] if summary["solved"] else None,
        **steady_rates(rows),
        "learner_waits": last_value(rows, "replay/learner_waits"),
        "refused_inserts": last_value(rows, "replay/refused_inserts"),
        "update_ms": median_of(rows, "timers/update_ms"),
        "sample_ms": median_of(rows, "timers/sample_ms"),
        "priorities_ms": median_of(rows, "timers/priorities_ms"),
        "cpu_share": sampler.shares(command_s),
        "peak_rss_mb": round(sampler.peak_total_rss_mb, 1),
        "load_1min": round(psutil.getloadavg()[0], 2),
    }


def collecting_cpu(row: dict) -> float:
    return sum(row["cpu_share"].get(role, 0.0) for role in COLLECTING)


def plain_collector_cpu(twos: list[dict], with_evaluator: float) -> float:
    """One collector's CPU without the evaluator: the 2-collector jobs' second one where it has a process of its
    own (collector 0 also hosts the evaluator), else what their shared process spends beyond the 1-collector
    jobs' (`with_evaluator`); with no 2-collector jobs, collector 0's process, evaluator and all."""
    own = [r["cpu_share"]["collectors"] for r in twos if "collectors" in r["cpu_share"]]
    if own:
        return statistics.median(own)
    if twos:
        return statistics.median(collecting_cpu(r) for r in twos) - with_evaluator
    return with_evaluator


def predicted_knee(rows: list[dict], config) -> dict:
    """docs/scaling.md's model from this latency's 1- and 2-collector jobs: the learner's appetite over one
    collector's rate, and the cores the collectors' own CPU (and the learner's CPU for their data) can have."""
    ones = [r for r in rows if r["collectors"] == 1]
    twos = [r for r in rows if r["collectors"] == 2]
    per_update_ms = statistics.median(r["update_ms"] + r["sample_ms"] + r["priorities_ms"] for r in ones)
    updates_per_s = 1000.0 / per_update_ms
    spi = config.replay.samples_per_insert
    # No rate limiter (spi 0): no appetite, the learner updates flat out.
    appetite = updates_per_s * config.learner.batch_size / spi if spi > 0 else None
    rate = statistics.median(r["steady_env_steps_per_s"] for r in ones)
    with_evaluator = statistics.median(collecting_cpu(r) for r in ones)
    collector_cpu = plain_collector_cpu(twos, with_evaluator)
    evaluator = max(0.0, with_evaluator - collector_cpu)
    if appetite is not None:
        # Below its appetite the learner waits for data: its update CPU grows with the collectors feeding it,
        # a share per collector; the rest of the driver's CPU (polling, progress, Ray's threads) is fixed.
        learner_per_collector = rate * spi / config.learner.batch_size * per_update_ms / 1000.0
        driver_base = statistics.median(
            max(0.0, r["cpu_share"].get("driver (learner)", 0.0) - r["steady_updates_per_s"] * per_update_ms / 1000.0)
            for r in ones
        )
    else:  # no rate limiter: the learner updates flat out, a core
        learner_per_collector, driver_base = 0.0, 1.0
    overhead = (
        evaluator
        + driver_base
        + statistics.median(r["cpu_share"].get("ray", 0.0) + r["cpu_share"].get("shards", 0.0) for r in ones)
    )
    cpu_bound = max(0.0, psutil.cpu_count() - overhead) / max(collector_cpu + learner_per_collector, 1e-9)
    by_appetite = None if appetite is None else appetite / rate
    knee = cpu_bound if by_appetite is None else min(by_appetite, cpu_bound)
    return {
        "learner_updates_per_s": round(updates_per_s, 1),
        "appetite_transitions_per_s": None if appetite is None else round(appetite),
        "one_collector_steps_per_s": round(rate),
        "one_collector_cpu_share": round(collector_cpu, 3),
        "collector_cpu_us_per_step": round(collector_cpu / rate * 1e6, 1),
        "learner_cpu_share_per_collector": round(learner_per_collector, 4),
        "fixed_cpu_share": round(overhead, 3),
        "knee_by_appetite": None if by_appetite is None else round(by_appetite, 1),
        "knee_by_cpu": round(cpu_bound, 1),
        "knee": round(knee, 1),
        # Past the knee steps/s stay flat, so a count's share of linear is knee / count: under 80% past this.
        "below_linear_from": round(knee / LINEAR, 1),
    }


def measured_knee(rows: list[dict]) -> dict:
    """The first collector count whose median steady steps/s falls below 80% of linear."""
    by_n: dict[int, list[float]] = {}
    for r in rows:
        if r["steady_env_steps_per_s"]:
            by_n.setdefault(r["collectors"], []).append(r["steady_env_steps_per_s"])
    medians = {n: statistics.median(v) for n, v in sorted(by_n.items())}
    base = medians.get(1)
    efficiency = {n: round(m / (n * base), 3) for n, m in medians.items()} if base else {}
    below = [n for n, e in efficiency.items() if e < LINEAR]
    # Keyed by the count as text, as scaling.json gives them back: one shape in memory and on disk.
    return {
        "steady_steps_per_s": {str(n): m for n, m in medians.items()},
        "efficiency": {str(n): e for n, e in efficiency.items()},
        "knee": below[0] if below else None,
        # The count before it, the last at 80% of linear or more: the knee lies between the two.
        "last_linear": max((n for n in efficiency if n < below[0]), default=None) if below else None,
    }


def summarize(rows: list[dict]) -> list[dict]:
    table = []
    for n in sorted({r["collectors"] for r in rows}):
        runs = [r for r in rows if r["collectors"] == n]
        times = [r["command_to_solve_s"] if r["solved"] else float("inf") for r in runs]
        median = statistics.median(times)
        learn = statistics.median(r["learn_s"] if r["solved"] and r["learn_s"] else float("inf") for r in runs)
        table.append(
            {
                "collectors": n,
                "solved": f"{sum(r['solved'] for r in runs)}/{len(runs)}",
                "median_command_to_solve_s": None if median == float("inf") else round(median, 1),
                "median_learn_s": None if learn == float("inf") else round(learn, 1),
                "median_steady_steps_per_s": round(statistics.median(r["steady_env_steps_per_s"] or 0 for r in runs)),
                "median_updates_per_s": round(statistics.median(r["steady_updates_per_s"] or 0 for r in runs), 1),
                "median_first_transition_s": statistics.median(r["first_transition_s"] or 0 for r in runs),
            }
        )
    for key, name in (("median_command_to_solve_s", "speedup"), ("median_learn_s", "learn_speedup")):
        one = next((t[key] for t in table if t["collectors"] == 1), None)
        for t in table:
            t[name] = round(one / t[key], 2) if one and t[key] else None
    return table


def plot(result: dict) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("docs/scaling.png needs matplotlib: pip install -e '.[plot]'")
        return
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for latency, block in result["latencies"].items():
        table = block["table"]
        ns = [t["collectors"] for t in table]
        (line,) = axes[0].plot(ns, [t["speedup"] or float("nan") for t in table], "o-", label=f"{latency} ms a step")
        axes[0].plot(
            ns,
            [t.get("learn_speedup") or float("nan") for t in table],
            "s--",
            color=line.get_color(),
            alpha=0.7,
            label=f"{latency} ms, learning only",
        )
        base = block["measured"]["steady_steps_per_s"].get("1")
        axes[1].plot(ns, [t["median_steady_steps_per_s"] for t in table], "o-", label=f"{latency} ms a step")
        if base:
            axes[1].plot(ns, [n * base for n in ns], ":", color="grey")
        for ax in axes if block["predicted"] else ():
            ax.axvline(block["predicted"]["knee"], linestyle="-.", alpha=0.5, color=line.get_color())
    ns = sorted({t["collectors"] for b in result["latencies"].values() for t in b["table"]})
    axes[0].plot(ns, ns, ":", color="grey", label="ideal")
    for ax, title in zip(
        axes, ("speed-up of the time to a confirmed solve", "steady env steps/s (dotted: linear)"), strict=True
    ):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("collectors (16 env copies each)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle("CartPole with a step that waits off the CPU, 2 cores, embedded (dash-dot: predicted knee)")
    fig.tight_layout()
    fig.savefig(PLOT, dpi=110)
    print(f"-> {PLOT}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--latencies", type=float, nargs="+", default=[2.0, 10.0])
    parser.add_argument("--collectors", type=int, nargs="+", default=[1, 2, 4, 8, 16, 32, 64])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--budget", type=float, default=600.0, help="run.max_wall_s of each job")
    parser.add_argument("--plot-only", action="store_true", help="redraw docs/scaling.png from scaling.json")
    args = parser.parse_args()
    if args.plot_only:
        plot(json.loads(OUT.read_text()))
        return
    from common.config import load

    config = load(CONFIG)
    # Latencies measured by an earlier invocation stay (one latency a run: `--latencies 10 --seeds 0 1 2`).
    kept = json.loads(OUT.read_text()).get("latencies", {}) if OUT.exists() else {}
    result: dict = {"config": str(CONFIG.relative_to(REPO)), "latencies": kept}
    for latency in args.latencies:
        rows = []
        for n in args.collectors:
            for seed in args.seeds:
                row = one_job(latency, n, seed, args.budget)
                rows.append(row)
                print(json.dumps(row), flush=True)
        block = {
            "rows": rows,
            "table": summarize(rows),
            "measured": measured_knee(rows),
            "predicted": predicted_knee(rows, config) if any(r["collectors"] == 1 for r in rows) else None,
        }
        result["latencies"][f"{latency:g}"] = block
        print(
            json.dumps({"latency_ms": latency, **{k: block[k] for k in ("table", "measured", "predicted")}}), flush=True
        )
        save("scaling", result)  # each latency as it ends: a long bench keeps what it measured
    plot(result)


if __name__ == "__main__":
    main()
