"""Shared helpers of the benchmarks: run a job as its own process, sample its memory."""

from __future__ import annotations

import json
import platform
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parents[2]
RESULTS = REPO / "docs" / "bench-results"


def tree_rss_mb(pid: int) -> float:
    try:
        root = psutil.Process(pid)
        procs = [root, *root.children(recursive=True)]
    except psutil.Error:
        return 0.0
    total = 0
    for p in procs:
        try:
            total += p.memory_info().rss
        except psutil.Error:
            pass
    return total / 2**20


def run_job(out_dir: Path, overrides: list[str], sample_every_s: float = 0.0, config: str | None = None) -> tuple[dict, list]:
    """`qfleet train` in a child process; returns (summary, [(t, rss_mb), ...])."""
    cmd = [sys.executable, "-m", "deploy.cli", "train", *([config] if config else []), "--out", str(out_dir)]
    for o in overrides:
        cmd += ["--set", o]
    start = time.time()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    samples, next_sample = [], sample_every_s  # the first after start-up
    while proc.poll() is None:
        now = time.time() - start
        if sample_every_s and now >= next_sample:
            samples.append((round(now, 1), round(tree_rss_mb(proc.pid), 1)))
            next_sample += sample_every_s
        time.sleep(0.2)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}")
    return json.loads((out_dir / "summary.json").read_text()), samples


def machine() -> dict:
    import gymnasium
    import ray
    import torch

    return {
        "date": date.today().isoformat(),
        "cpu": platform.processor() or platform.machine(),
        "cores": psutil.cpu_count(),
        "memory_gb": round(psutil.virtual_memory().total / 2**30, 1),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "ray": ray.__version__,
        "gymnasium": gymnasium.__version__,
    }


def save(name: str, result: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps({"machine": machine(), **result}, indent=2) + "\n")
    return path
