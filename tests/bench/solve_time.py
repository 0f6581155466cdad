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

import sys
import tempfile
from pathlib import Path

from common_bench import head_to_head, job_figures, last_json_line, run_job, save, seeds_arg, side_by_side

HERE = Path(__file__).parent


def qfleet_run(seed: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        summary, samples = run_job(Path(tmp), [f"run.seed={seed}"], sample_every_s=0.5)
    return {
        **job_figures(seed, summary, "confirmations"),
        "peak_rss_mb": max(rss for _, rss, _ in samples),
        "peak_pss_mb": max(pss for _, _, pss in samples),
    }


def sb3_run(seed: int) -> dict:
    return last_json_line([sys.executable, str(HERE / "sb3_peer.py"), "--seed", str(seed)])


def main() -> None:
    qfleet, sb3 = side_by_side(seeds_arg(), qfleet_run, "sb3", sb3_run)
    result = {
        "criterion": "greedy eval mean >= 475 over 20 episodes, confirmed by a mean >= 475 over 100 fresh episodes",
        **head_to_head(qfleet, "sb3", sb3),
        "peak_rss_mb": max(r["peak_rss_mb"] for r in qfleet),
        "peak_pss_mb": max(r["peak_pss_mb"] for r in qfleet),
    }
    path = save("solve_time", result)
    print(
        f"time to solve: qfleet median {result['qfleet_median_s']}s, SB3 median {result['sb3_median_s']}s, ratio {result['ratio']}; peak {result['peak_rss_mb']:.0f} MB RSS summed, {result['peak_pss_mb']:.0f} MB PSS -> {path}"
    )


if __name__ == "__main__":
    main()
