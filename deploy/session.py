"""The embedded Ray's processes of a run, recorded so none outlives its driver.

After a driver is SIGKILLed, two of its embedded Ray's agents outlive it
(orphans of init, renamed by setproctitle, deaf to SIGTERM, about 165 MB).
`record_session` notes the driver and its Ray's processes in
RUN_DIR/ray_session.json; `start_reaper` starts a small watcher process (in
its own session, so a Ctrl-C to the terminal does not reach it) that waits
for the driver to end, however it ends, and then kills what is left of that
Ray. `qfleet resume` reaps too, for runs of older versions.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import psutil

from common.files import write_atomic

SESSION_FILE = "ray_session.json"


def record_session(out_dir: Path) -> None:
    """Note this driver and the processes of its embedded Ray, for reap_orphans()."""
    me = psutil.Process()
    processes = []
    for proc in me.children(recursive=True):
        try:
            processes.append({"pid": proc.pid, "create_time": proc.create_time()})
        except psutil.Error:
            pass
    info = {"driver_pid": me.pid, "driver_create_time": me.create_time(), "processes": processes}
    write_atomic(Path(out_dir) / SESSION_FILE, json.dumps(info).encode())


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _read_session(run_dir: Path) -> dict:
    """The session file's driver and processes, each entry checked (pid an
    int, create_time a number); {} where there is no readable file. A
    malformed entry is dropped, never handed to psutil."""
    try:
        info = json.loads((Path(run_dir) / SESSION_FILE).read_text())
    except (OSError, ValueError, RecursionError):
        return {}
    if not isinstance(info, dict):
        return {}
    checked = {}
    if isinstance(info.get("driver_pid"), int) and _is_number(info.get("driver_create_time")):
        checked.update(driver_pid=info["driver_pid"], driver_create_time=float(info["driver_create_time"]))
    processes = info.get("processes")
    checked["processes"] = [
        {"pid": p["pid"], "create_time": float(p["create_time"])}
        for p in (processes if isinstance(processes, list) else [])
        if isinstance(p, dict) and isinstance(p.get("pid"), int) and _is_number(p.get("create_time"))
    ]
    return checked


def _alive(pid: int, create_time: float) -> psutil.Process | None:
    """The process, if `pid` still names the one recorded (not a reused pid)."""
    try:
        proc = psutil.Process(pid)
        if abs(proc.create_time() - create_time) < 1e-3 and proc.status() != psutil.STATUS_ZOMBIE:
            return proc
    except psutil.Error:
        pass
    return None


def session_leftovers(run_dir: Path) -> list[psutil.Process]:
    """Processes of the run's embedded Ray that are still alive."""
    info = _read_session(run_dir)
    found = [_alive(p["pid"], p["create_time"]) for p in info.get("processes", [])]
    return [p for p in found if p is not None]


def driver_alive(run_dir: Path) -> int | None:
    """The pid of the run's driver if it is still running, else None."""
    info = _read_session(run_dir)
    proc = _alive(info["driver_pid"], info["driver_create_time"]) if "driver_pid" in info else None
    return proc.pid if proc else None


def reap_orphans(run_dir: Path) -> int:
    """After a driver was SIGKILLed, two of its embedded Ray's agents outlive
    it (orphans of init, renamed by setproctitle, deaf to SIGTERM). Once that
    driver is gone, kill what is left of its Ray; returns how many."""
    if driver_alive(run_dir) is not None:
        return 0
    leftovers = session_leftovers(run_dir)
    for proc in leftovers:
        try:
            proc.kill()
        except psutil.Error:
            pass
    return len(leftovers)


REAPER_POLL_S = 1.0


def start_reaper(run_dir: Path) -> None:
    """Watch this driver from another process and reap its Ray once it is gone."""
    subprocess.Popen(
        [sys.executable, "-m", "deploy.session", str(Path(run_dir).resolve())],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True, close_fds=True,
    )


def _watch(run_dir: Path) -> None:
    try:
        os.nice(19)  # it only waits: never take CPU from the job's start-up
    except OSError:
        pass
    info = _read_session(run_dir)
    pid, created = info.get("driver_pid", -1), info.get("driver_create_time", 0.0)
    while _alive(pid, created) is not None:
        time.sleep(REAPER_POLL_S)
    time.sleep(2 * REAPER_POLL_S)  # a driver that ended cleanly has shut its Ray down by now
    reap_orphans(run_dir)


if __name__ == "__main__":
    _watch(Path(sys.argv[1]))
