"""The pixel grid world's config on a busy machine: seeds 0-4, each beside another job.

    python tests/bench/pixel_gridworld.py [--seeds 0 1 2 3 4] [--alone]

For each seed in turn, `qfleet train deploy/configs/gridworld-pixels.toml
--set run.seed=S` as its own process, with `qfleet tabular gridworld --algo
q-learning --episodes 20000000` running beside it the whole time (a second
job that keeps one of the two cores busy), unless --alone. Solved is the
config's own criterion: q_error (max |Q - Q*|) below run.target_q_error with
the greedy policy optimal everywhere, within run.max_wall_s. Writes each
run's time to solve, updates and final q_error, and the median, to
docs/bench-results/pixel_gridworld.json.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

from common_bench import median_time, run_job, save

ROOT = Path(__file__).resolve().parents[2]
CONFIG = (
    "deploy/configs/gridworld-pixels.toml"  # as recorded; run from its absolute path (run_all.py's cwd is tests/bench)
)
BESIDE = [
    sys.executable,
    "-m",
    "deploy.cli",
    "tabular",
    "gridworld",
    "--algo",
    "q-learning",
    "--episodes",
    "20000000",
    "--json",
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--alone", action="store_true", help="no other job beside the runs")
    args = parser.parse_args()
    beside = None if args.alone else subprocess.Popen(BESIDE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    runs = []
    try:
        for seed in args.seeds:
            with tempfile.TemporaryDirectory() as tmp:
                summary, _ = run_job(Path(tmp), [f"run.seed={seed}"], config=str(ROOT / CONFIG))
            run = {
                "seed": seed,
                "solved": summary["solved"],
                "time_to_solve_s": summary["time_to_solve_s"],
                "learner_updates": summary["learner_updates"],
                "q_error": summary.get("q_error"),
                "wall_s": summary["wall_s"],
                "beside_still_running": beside is not None and beside.poll() is None,
            }
            runs.append(run)
            shown = f"{run['time_to_solve_s']:.1f} s" if run["solved"] else "unsolved"
            print(f"seed {seed}: {shown}, {run['learner_updates']} updates, q_error {run['q_error']:.3f}", flush=True)
    finally:
        if beside is not None:
            beside.kill()
    median = median_time(runs)
    print(f"median time to solve: {median:.1f} s" if median is not None else "median: unsolved")
    path = save(
        "pixel_gridworld",
        {
            "config": CONFIG,
            "beside": None if args.alone else " ".join(BESIDE[3:]),
            "runs": runs,
            "median_time_to_solve_s": median,
            "solved": sum(r["solved"] for r in runs),
        },
    )
    print(path)


if __name__ == "__main__":
    main()
