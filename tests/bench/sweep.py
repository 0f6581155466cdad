"""Time to solve CartPole-v1 over seeds, for settings side by side: how the defaults were chosen.

    python tests/bench/sweep.py --seeds 0 1 2 3 4 --variant base= --variant spi2=replay.samples_per_insert=2

Each variant is NAME=OVERRIDE[;OVERRIDE...] (an empty list is the default
config). Runs go seed by seed, every variant in turn for one seed before the
next seed, so a slow minute of this noisy machine hurts all variants alike.
Prints one line per run and, per variant, the median time to solve and the
median updates to solve (an unsolved run counts as slower than any solved
one); writes docs/bench-results/sweep.json.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from common_bench import median_solved, run_job, save


def rounded(value: float | None) -> float | None:
    return None if value is None else round(value, 2)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--variant", action="append", required=True, help="NAME=key=value[;key=value...]")
    args = parser.parse_args()
    variants = {}
    for v in args.variant:
        name, _, overrides = v.partition("=")
        variants[name] = [o for o in overrides.split(";") if o]
    runs: dict[str, list[dict]] = {name: [] for name in variants}
    for seed in args.seeds:
        for name, overrides in variants.items():
            with tempfile.TemporaryDirectory() as tmp:
                summary, _ = run_job(Path(tmp), [*overrides, f"run.seed={seed}"])
            run = {k: summary[k] for k in ("solved", "time_to_solve_s", "learner_updates", "env_steps")}
            runs[name].append(run)
            print(f"{name:>12} seed {seed}: {run}", flush=True)
    result = {}
    for name, rs in runs.items():
        times = [r["time_to_solve_s"] if r["solved"] else None for r in rs]
        updates = [r["learner_updates"] if r["solved"] else None for r in rs]
        result[name] = {
            "overrides": variants[name],
            "median_s": rounded(median_solved(times)),
            "median_updates": rounded(median_solved(updates)),
            "runs": rs,
        }
        shown = sorted(float("inf") if t is None else round(t, 1) for t in times)
        print(
            f"{name:>12}: median {result[name]['median_s']} s, {result[name]['median_updates']} updates; times {shown}"
        )
    save("sweep", {"seeds": args.seeds, "variants": result})


if __name__ == "__main__":
    main()
