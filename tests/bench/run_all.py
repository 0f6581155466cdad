"""`make bench`: every benchmark in turn (not tests: nothing here asserts a speed)."""

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent

for script in ("replay_bench.py", "solve_time.py", "soak.py"):
    print(f"== {script}", flush=True)
    subprocess.run([sys.executable, str(HERE / script)], check=True, cwd=HERE)
