"""Soak: a 10-minute CartPole run whose process-tree memory is sampled every 10 s.

    python tests/bench/soak.py [--seconds 600]

The target is set out of reach so the job runs its whole budget; the result
(first, last and peak samples, all samples) goes to docs/bench-results/soak.json.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from common_bench import run_job, save


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=600.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        summary, samples = run_job(
            Path(tmp),
            ["run.target_return=1e9", f"run.max_wall_s={args.seconds}", "run.max_env_steps=1000000000"],
            sample_every_s=10.0,
        )
    rss = [m for _, m, _ in samples]
    result = {
        "seconds": args.seconds,
        "first_mb": rss[0] if rss else None,
        "last_mb": rss[-1] if rss else None,
        "peak_mb": max(rss) if rss else None,
        "default_config": summary["config"],
        "env_steps": summary["env_steps"],
        "learner_updates": summary["learner_updates"],
        "samples": samples,
    }
    path = save("soak", result)
    print(
        f"soak {args.seconds:.0f}s: first {result['first_mb']} MB, last {result['last_mb']} MB, peak {result['peak_mb']} MB -> {path}"
    )


if __name__ == "__main__":
    main()
