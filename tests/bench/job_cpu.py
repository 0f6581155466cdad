"""A job as its own process, its CPU sampled by process role (psutil, every second), and the rows of its
metrics.jsonl: what the scaling bench and the MinAtar updates bench read."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import psutil

from tests.bench.common_bench import REPO

ROLES = (
    ("ray::EvaluatingCollector", "collector 0 + evaluator"),
    ("ray::CollectorHost", "collector hosts"),  # actors.collectors_per_process > 1: collectors (and the evaluator)
    ("ray::Collector", "collectors"),
    ("ray::WireShard", "shards"),
    ("ray::Learner", "learner"),
)


def role_of(proc: psutil.Process, root: int) -> str:
    if proc.pid == root:
        return "driver (learner)"
    try:
        name = " ".join(proc.cmdline()[:1]) or proc.name()
    except psutil.Error:
        return "ray"
    for prefix, role in ROLES:
        if name.startswith(prefix):
            return role
    return "ray"


class CpuSampler:
    """CPU seconds by role over a process tree; each process's last reading counts (one that exits keeps its last)."""

    def __init__(self, root: int) -> None:
        self.root = root
        self.seen: dict[int, tuple[str, float, float]] = {}  # pid -> (role, cpu_s, rss_mb)
        self.peak_total_rss_mb = 0.0

    def sample(self) -> None:
        try:
            top = psutil.Process(self.root)
            procs = [top, *top.children(recursive=True)]
        except psutil.Error:
            return
        total = 0.0
        for p in procs:
            try:
                with p.oneshot():
                    t = p.cpu_times()
                    rss = p.memory_info().rss / 2**20
            except psutil.Error:
                continue
            # A Ray worker is "ray::IDLE" until it takes its actor: asked again until it has a role.
            known = self.seen.get(p.pid)
            role = known[0] if known and known[0] != "ray" else role_of(p, self.root)
            self.seen[p.pid] = (role, t.user + t.system + t.children_user + t.children_system, rss)
            total += rss
        self.peak_total_rss_mb = max(self.peak_total_rss_mb, total)

    def shares(self, wall_s: float) -> dict[str, float]:
        by_role: dict[str, float] = {}
        for role, cpu, _ in self.seen.values():
            by_role[role] = by_role.get(role, 0.0) + cpu
        return {role: round(cpu / wall_s, 3) for role, cpu in sorted(by_role.items())}


def metrics_rows(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]


def last_value(rows: list[dict], key: str) -> float | None:
    values = [r[key] for r in rows if key in r]
    return values[-1] if values else None


def median_of(rows: list[dict], key: str) -> float | None:
    values = [r[key] for r in rows if key in r]
    return round(statistics.median(values), 4) if values else None


def train_sampled(config: Path, overrides: list[str], run: Path, err_path: Path) -> CpuSampler:
    """`qfleet train CONFIG --out RUN --set ...` to its end, its process tree's CPU sampled every second
    (RuntimeError with its stderr's tail if it fails); returns the sampler."""
    cmd = [sys.executable, "-m", "deploy.cli", "train", str(config), "--out", str(run)]
    for o in overrides:
        cmd += ["--set", o]
    # Its stderr to a file, not a pipe nobody reads until the end: a full pipe would stop the job mid-run.
    with open(err_path, "w+") as err:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=err)
        sampler = CpuSampler(proc.pid)
        while proc.poll() is None:
            sampler.sample()
            time.sleep(1.0)
        err.seek(0)
        stderr = err.read()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}: {stderr[-2000:]}")
    return sampler


def rates_between(rows: list[dict], counts) -> tuple[float, float, float] | None:
    """(env steps/s, updates/s, seconds) from the first progress row that `counts(row)` to the last, None without two."""
    progress = [r for r in rows if "charts/learner_updates" in r and counts(r)]
    if len(progress) < 2:
        return None
    first, last = progress[0], progress[-1]
    dt = last["time"] - first["time"]
    steps = (last["step"] - first["step"]) / dt
    updates = (last["charts/learner_updates"] - first["charts/learner_updates"]) / dt
    return steps, updates, dt
