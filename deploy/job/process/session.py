"""The embedded Ray's processes of a run, recorded so none outlives its driver. More: docs/modules.md."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

from common.files import write_atomic
from deploy.rundir.layout import SESSION_FILE
from deploy.rundir.session import driver_alive, process_alive, read_session, session_leftovers

# The reaper this driver started: one of its children, but not one of its Ray's.
_reaper_pid: int | None = None
# The embedded Ray's private directory (deploy/job/ray/ray_session.py) starts so, in the temp dir.
RAY_DIR_PREFIX = "qfleet-ray-"


def record_session(out_dir: Path, ray_dir: Path | None = None) -> None:
    """Note this driver and the processes of its embedded Ray, for reap_orphans(),
    and the Ray's private directory (`ray_dir`), for the reaper to remove
    should the driver die without doing so."""
    me = psutil.Process()
    processes = []
    for proc in me.children(recursive=True):
        if proc.pid == _reaper_pid:
            continue
        try:
            processes.append({"pid": proc.pid, "create_time": proc.create_time()})
        except psutil.Error:
            pass
    info: dict = {"driver_pid": me.pid, "driver_create_time": me.create_time(), "processes": processes}
    if ray_dir is not None:
        info["ray_dir"] = str(ray_dir)
    write_atomic(Path(out_dir) / SESSION_FILE, json.dumps(info).encode())


def reap_orphans(run_dir: Path, seen: dict[int, float] | None = None) -> int:
    """After a driver was SIGKILLed, two of its embedded Ray's agents outlive
    it (orphans of init, renamed by setproctitle, deaf to SIGTERM). Once that
    driver is gone, kill what is left of its Ray (the session file's
    processes, the `seen` ones a reaper watched, and their descendants);
    returns how many."""
    if driver_alive(run_dir) is not None:
        return 0
    # Not this process: a reaper started before ray.init is one of the driver's children the file lists.
    leftovers = [p for p in session_leftovers(run_dir) if p.pid != os.getpid()]
    for pid, created in (seen or {}).items():
        proc = process_alive(pid, created)
        if proc is not None and all(p.pid != pid for p in leftovers):
            leftovers.append(proc)
    leftovers += [p for p in _ray_session_processes(read_session(run_dir)) if all(q.pid != p.pid for q in leftovers)]
    for proc in list(leftovers):
        try:
            leftovers += [
                c
                for c in proc.children(recursive=True)
                if c.pid != os.getpid() and all(p.pid != c.pid for p in leftovers)
            ]
        except psutil.Error:
            pass
    for proc in leftovers:
        try:
            proc.kill()
        except psutil.Error:
            pass
    return len(leftovers)


def _ray_session_processes(info: dict) -> list[psutil.Process]:
    """Every live process with a file open in the recorded driver's Ray
    session directory. Ray names that directory after the driver that
    started it (/tmp/ray/session_<date>_<time>_<usec>_<driver pid>), and each
    of its processes keeps its logs open there, workers and the agents that
    setproctitle renames alike. This finds them however the driver died,
    including the ones a reaper starved of CPU on a busy machine polled too
    late to see (started and orphaned between two of its polls)."""
    if "driver_pid" not in info:
        return []
    suffix = f"_{info['driver_pid']}"
    found = []
    for proc in psutil.process_iter():
        if proc.pid == os.getpid():
            continue
        try:
            if proc.create_time() < info["driver_create_time"] - 1e-3:
                continue  # older than the driver: a reused pid's session, not this one
            paths = [f.path for f in proc.open_files()]
        except psutil.Error:
            continue
        if any(part.startswith("session_") and part.endswith(suffix) for path in paths for part in Path(path).parts):
            found.append(proc)
    return found


REAPER_POLL_S = 0.5


def start_reaper(run_dir: Path) -> None:
    """Watch this driver from another process and reap its Ray once it is gone."""
    global _reaper_pid
    _reaper_pid = subprocess.Popen(
        [sys.executable, "-m", "deploy.job.process.session", str(Path(run_dir).resolve())],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
        close_fds=True,
    ).pid


def _watch(run_dir: Path) -> None:
    try:
        os.nice(10)  # it mostly waits: leave the CPU to the job's start-up, yet wake in time on a busy machine
    except OSError:
        pass
    info = read_session(run_dir)
    if "driver_pid" not in info:
        return
    # Started before ray.init: the driver's descendants are watched from the
    # first moment, so a driver killed inside ray.init (before it could write
    # its Ray's processes down) leaves nothing behind either.
    seen: dict[int, float] = {}
    while (driver := process_alive(info["driver_pid"], info["driver_create_time"])) is not None:
        try:
            for child in driver.children(recursive=True):
                if child.pid != os.getpid():
                    seen[child.pid] = child.create_time()
        except psutil.Error:
            pass
        time.sleep(REAPER_POLL_S)
    time.sleep(2 * REAPER_POLL_S)  # a driver that ended cleanly has shut its Ray down by now
    reap_orphans(run_dir, seen)
    if worker_logs_wanted():
        return  # asked to keep Ray's files (deploy/job/ray/ray_session.py keeps them too)
    recorded = read_session(run_dir).get("ray_dir")
    if not remove_left_ray_dir(recorded, info["driver_pid"]):  # not recorded (killed inside ray.init): by its name
        for found in _ray_dirs_of(info):
            remove_left_ray_dir(str(found), info["driver_pid"])


def worker_logs_wanted() -> bool:
    """QFLEET_WORKER_LOGS=1: Ray's workers print to the terminal and Ray's files are kept (read here,
    in the reaper, which imports no ray, and by deploy/job/ray/ray_session.py)."""
    return os.environ.get("QFLEET_WORKER_LOGS", "") == "1"


def _temp_dirs() -> set[str]:
    return {os.path.abspath(d) for d in (tempfile.gettempdir(), "/tmp", os.environ.get("RAY_TMPDIR") or "/tmp")}


def _ray_dirs_of(info: dict) -> list[Path]:
    """The private Ray directories the recorded driver made: Ray names its
    session directory after the driver that started it (session_..._PID)."""
    suffix = f"_{info['driver_pid']}"
    found = []
    for base in _temp_dirs():
        for candidate in Path(base).glob(f"{RAY_DIR_PREFIX}*"):
            try:
                sessions = list((candidate / "ray").glob(f"session_*{suffix}"))
                if sessions and candidate.lstat().st_mtime >= info["driver_create_time"] - 1.0:
                    found.append(candidate)
            except OSError:
                continue
    return found


def remove_left_ray_dir(recorded: object, driver_pid: int) -> bool:
    """Remove the private Ray directory a dead driver recorded, if it is one:
    named RAY_DIR_PREFIX + 8 characters directly in a temp dir, a real
    directory (not a link) of this user's, mode 0700, holding a Ray session
    named after that driver (session_..._PID). Anything else the file names
    is left alone (only the reaper, reading the file its own driver just
    wrote, calls this). True if removed."""
    if not isinstance(recorded, str):
        return False
    path = Path(recorded)
    temp_dirs = _temp_dirs()
    if not (path.name.startswith(RAY_DIR_PREFIX) and len(path.name) == len(RAY_DIR_PREFIX) + 8):
        return False
    if str(path.parent) not in temp_dirs:
        return False
    try:
        info = os.lstat(path)
    except OSError:
        return False
    if not stat.S_ISDIR(info.st_mode) or info.st_uid != os.getuid() or stat.S_IMODE(info.st_mode) != 0o700:
        return False
    if not list((path / "ray").glob(f"session_*_{driver_pid}")):
        return False  # not that driver's Ray
    shutil.rmtree(path, ignore_errors=True)
    return True


if __name__ == "__main__":
    _watch(Path(sys.argv[1]))
