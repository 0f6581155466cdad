"""Time to solve CartPole-v1: qfleet's default job against Stable-Baselines3, side by side.

    python tests/bench/solve_time.py [--seeds 0 1 2]

Solved (both sides alike): a greedy screening evaluation over 20 episodes
with mean return >= 475, confirmed on 100 fresh episodes of the same policy
with a mean >= 475 too. For each seed, in turn: `qfleet train` with the
default config as its own process (timed from the command's start, Ray
start-up included, to the end of the solving confirmation; peak memory of
its whole process tree sampled every 0.5 s, RSS and PSS summed), then SB3's
DQN with the rl-zoo settings (sb3_peer.py: screened every 2,500 steps, its
evaluation time, confirmations included, not counted; qfleet's evaluations
run beside its training, so their time counts). Reports both medians and
their ratio to docs/bench-results/solve_time.json.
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


def qfleet_run(seed: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        summary, samples = run_job(Path(tmp), [f"run.seed={seed}"], sample_every_s=0.5)
    return {
        "seed": seed,
        "solved": summary["solved"],
        "time_to_solve_s": summary["time_to_solve_s"],
        "env_steps": summary["env_steps"],
        "learner_updates": summary["learner_updates"],
        "confirmations": summary["confirmations"],
        "peak_rss_mb": max(rss for _, rss, _ in samples),
        "peak_pss_mb": max(pss for _, _, pss in samples),
    }


def sb3_run(seed: int) -> dict:
    out = subprocess.run(
        [sys.executable, str(HERE / "sb3_peer.py"), "--seed", str(seed)], check=True, capture_output=True, text=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = parser.parse_args()
    qfleet, sb3 = [], []
    for seed in args.seeds:
        qfleet.append(qfleet_run(seed))
        print("qfleet", qfleet[-1], flush=True)
        sb3.append(sb3_run(seed))
        print("sb3", {k: v for k, v in sb3[-1].items() if k != "evals"}, flush=True)
    q, s = median_time(qfleet), median_time(sb3)
    result = {
        "criterion": "greedy eval mean >= 475 over 20 episodes, confirmed by a mean >= 475 over 100 fresh episodes",
        "qfleet_runs": qfleet,
        "sb3_runs": sb3,
        "qfleet_median_s": q,
        "sb3_median_s": s,
        "ratio": round(q / s, 3) if q and s else None,
        "peak_rss_mb": max(r["peak_rss_mb"] for r in qfleet),
        "peak_pss_mb": max(r["peak_pss_mb"] for r in qfleet),
    }
    path = save("solve_time", result)
    print(
        f"time to solve: qfleet median {q}s, SB3 median {s}s, ratio {result['ratio']}; peak {result['peak_rss_mb']:.0f} MB RSS summed, {result['peak_pss_mb']:.0f} MB PSS -> {path}"
    )


if __name__ == "__main__":
    main()
