"""Time to solve CartPole-v1 with the default config, 3 seeds, from the command's start.

    python tests/bench/solve_time.py [--seeds 0 1 2]

Each seed runs `qfleet train` as its own process (Ray start-up included);
reports the median time to solve, env steps and updates at that point, and
the peak memory of the whole process tree (sampled every 0.5 s).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from common_bench import run_job, save


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = parser.parse_args()
    runs = []
    for seed in args.seeds:
        with tempfile.TemporaryDirectory() as tmp:
            summary, samples = run_job(Path(tmp), [f"run.seed={seed}"], sample_every_s=0.5)
        runs.append({
            "seed": seed,
            "solved": summary["solved"],
            "time_to_solve_s": summary["time_to_solve_s"],
            "env_steps": summary["env_steps"],
            "learner_updates": summary["learner_updates"],
            "peak_rss_mb": max(m for _, m in samples),
        })
        print(runs[-1], flush=True)
    times = [r["time_to_solve_s"] for r in runs if r["solved"]]
    median_run = sorted(runs, key=lambda r: r["time_to_solve_s"] or 1e9)[len(runs) // 2]
    result = {
        "runs": runs,
        "all_solved": len(times) == len(runs),
        "median_time_to_solve_s": statistics.median(times) if times else None,
        "median_run": median_run,
        "peak_rss_mb": max(r["peak_rss_mb"] for r in runs),
    }
    path = save("solve_time", result)
    print(f"median time to solve {result['median_time_to_solve_s']:.1f}s over {len(runs)} seeds; peak {result['peak_rss_mb']:.0f} MB -> {path}")


if __name__ == "__main__":
    main()
