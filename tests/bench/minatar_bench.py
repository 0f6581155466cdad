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

import sys
import tempfile
from pathlib import Path

from common_bench import head_to_head, last_json_line, run_job, save, seeds_arg, side_by_side

HERE = Path(__file__).parent
CONFIG = HERE / "configs" / "minatar-breakout-race.toml"
CRITERION = "greedy eval mean >= 5 over 20 episodes, MinAtar/Breakout-v1"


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
    return last_json_line([sys.executable, str(HERE / "bare_minatar.py"), "--seed", str(seed), "--max-s", "300"])


def main() -> None:
    qfleet, bare = side_by_side(seeds_arg(), qfleet_run, "bare", bare_run)
    result = {"criterion": CRITERION, **head_to_head(qfleet, "bare", bare, "time_to_target_s")}
    path = save("minatar", result)
    q, b = result["qfleet_median_s"], result["bare_median_s"]
    print(f"MinAtar Breakout to 5: qfleet median {q}s, bare DQN median {b}s, ratio {result['ratio']} -> {path}")


if __name__ == "__main__":
    main()
