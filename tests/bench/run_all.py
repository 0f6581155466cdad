"""`make bench`: every benchmark in turn, then docs/benchmarks.md from their results.

Nothing here asserts a speed: benchmarks report, tests assert behaviour.
    python tests/bench/run_all.py [--skip-soak] [--only SCRIPT ...]
(the soak takes 10 minutes, minatar_levels.py 140: five games of 20 minutes, Breakout three times;
minatar_updates.py 24: four 3-minute jobs on each of two games;
serve_bench.py about 5)
"""

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent
BENCHES = [
    "replay_bench.py",
    "learner_bench.py",
    "collection_bench.py",
    "solve_time.py",
    "pixel_gridworld.py",
    "minatar_bench.py",
    "minatar_levels.py",
    "minatar_updates.py",
    "pong_bench.py",
    "envs_bench.py",
    "scaling_bench.py",
    "serve_bench.py",
    "soak.py",
]

parser = argparse.ArgumentParser()
parser.add_argument("--skip-soak", action="store_true")
parser.add_argument(
    "--only", nargs="+", default=None, metavar="SCRIPT", help="run only these (e.g. minatar_bench.py), then the report"
)
args = parser.parse_args()
for script in BENCHES:
    if (script == "soak.py" and args.skip_soak) or (args.only and script not in args.only):
        continue
    print(f"== {script}", flush=True)
    subprocess.run([sys.executable, str(HERE / script)], check=True, cwd=HERE)
subprocess.run([sys.executable, str(HERE / "report.py")], check=True, cwd=HERE)
subprocess.run([sys.executable, str(HERE / "scaling_doc.py")], check=True, cwd=HERE)  # docs/scaling.md's figures
