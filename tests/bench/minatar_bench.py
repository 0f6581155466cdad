"""MinAtar Breakout from pixels: qfleet's job against a bare single-process double DQN, side by side.

    python tests/bench/minatar_bench.py [--seeds 0 1 2]

For each seed, in turn: `qfleet train deploy/configs/minatar-breakout.toml`
as its own process (timed from the command's start, Ray start-up included,
to the start of the first greedy evaluation of 20 episodes with a mean of 5
or more), then bare_minatar.py with the same network and settings (timed
from its process's start, evaluation time excluded). Reports both medians
and their ratio to docs/bench-results/minatar.json. The goal is a ratio of
0.6 or less: the two cores collect and learn at once.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from common_bench import median_time, run_job, save

HERE = Path(__file__).parent
CONFIG = HERE / "configs" / "minatar-breakout-race.toml"


def qfleet_run(seed: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        summary, samples = run_job(Path(tmp), [f"run.seed={seed}"], config=CONFIG, sample_every_s=1.0)
    return {
        "seed": seed,
        "solved": summary["solved"],
        "time_to_target_s": summary["time_to_solve_s"],
        "best_eval_return": summary["best_eval_return"],
        "env_steps": summary["env_steps"],
        "learner_updates": summary["learner_updates"],
        "peak_rss_mb": max(rss for _, rss, _ in samples),
    }


def bare_run(seed: int) -> dict:
    out = subprocess.run(
        [sys.executable, str(HERE / "bare_minatar.py"), "--seed", str(seed), "--max-s", "300"],
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = parser.parse_args()
    qfleet, bare = [], []
    for seed in args.seeds:
        qfleet.append(qfleet_run(seed))
        print("qfleet", qfleet[-1], flush=True)
        bare.append(bare_run(seed))
        print("bare", {k: v for k, v in bare[-1].items() if k != "evals"}, flush=True)
    q, b = median_time(qfleet, "time_to_target_s"), median_time(bare, "time_to_target_s")
    result = {
        "criterion": "greedy eval mean >= 5 over 20 episodes, MinAtar/Breakout-v1",
        "qfleet_runs": qfleet,
        "bare_runs": bare,
        "qfleet_median_s": q,
        "bare_median_s": b,
        "ratio": round(q / b, 3) if q and b else None,
    }
    path = save("minatar", result)
    print(f"MinAtar Breakout to 5: qfleet median {q}s, bare DQN median {b}s, ratio {result['ratio']} -> {path}")


if __name__ == "__main__":
    main()
