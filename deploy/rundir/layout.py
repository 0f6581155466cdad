"""One run, one directory: a run directory is claimed, locked, and never mixed with another run. More: docs/modules.md."""

from __future__ import annotations

import errno
import fcntl
import json
import os
import stat
import sys
import time
from datetime import datetime
from pathlib import Path

from common.errors import RefusedInput
from common.files import UnsafeFile, read_bounded, refuse_regular_fd


class RunDirError(RefusedInput):
    """A run directory that cannot be used: in use, holding another run, not
    writable, full. Before a run starts, a refusal; once it runs, a failed run."""


# Every name in a run directory. The checkpoint directory's own files are
# rundir/checkpoint.py's.
CONFIG_FILE = "config.json"  # the validated config, as the run took it
SUMMARY_FILE = "summary.json"
METRICS_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tb"
CHECKPOINT_DIR = "checkpoint"
BEST_POLICY_FILE = "best-policy.msgpack"
SESSION_FILE = "ray_session.json"  # the driver and its embedded Ray's processes (rundir/session.py)
LOCK_FILE = ".qfleet.lock"
SNAPSHOT_PREFIX = "replay-shard-"
SNAPSHOT_GLOB = f"{SNAPSHOT_PREFIX}*.msgpack"
SUMMARY_MAX_BYTES = 16 << 20  # a summary.json is a few KB; its confirmations list grows by one line a confirmation


def snapshot_name(shard: int) -> str:
    """Replay shard `shard`'s snapshot, beside the checkpoint."""
    return f"{SNAPSHOT_PREFIX}{shard}.msgpack"


# What marks a directory as holding a run (the replay snapshots too).
RUN_MARKERS = (CONFIG_FILE, SUMMARY_FILE, METRICS_FILE, CHECKPOINT_DIR, BEST_POLICY_FILE, SESSION_FILE, TENSORBOARD_DIR)


def holds_a_run(run_dir: Path) -> list[str]:
    """The names in run_dir that belong to a run (empty: none); a dangling link counts."""
    if not run_dir.is_dir():
        return []
    found = [name for name in RUN_MARKERS if os.path.lexists(run_dir / name)]
    return found + sorted(p.name for p in run_dir.glob(SNAPSHOT_GLOB))


def refuse_links(run_dir: Path) -> None:
    """RunDirError naming the first link or special file (a FIFO, a device) found
    in run_dir, at any depth: qfleet writes a run's files by name, and a name
    planted as a link would take that write outside the run. run_dir itself
    may be a link (the user's own choice of --out)."""
    for parent, dirs, names in os.walk(run_dir):  # followlinks=False: a linked directory is listed, not entered
        for name in dirs + names:
            path = Path(parent) / name
            try:
                mode = os.lstat(path).st_mode
            except FileNotFoundError:
                continue  # removed meanwhile (an atomic write's temporary)
            if stat.S_ISLNK(mode):
                raise RunDirError(
                    f"{path}: a symbolic link in a run directory; qfleet writes through no links (it could write "
                    "outside the run): remove it"
                )
            if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
                raise RunDirError(
                    f"{path}: not a regular file (a FIFO, a device or a socket) in a run directory: remove it"
                )


def finished(run_dir: Path) -> str | None:
    """Why a run is over for good, from its summary.json (solved and stopped,
    or at its step or time budget, which counts all its sessions), or None
    where a resume could go on: interrupted, failed, killed before it wrote
    a summary, or a summary that cannot be read."""
    try:
        summary = json.loads(read_bounded(run_dir / SUMMARY_FILE, SUMMARY_MAX_BYTES, "a summary.json"))
        status, reason = summary.get("status"), summary.get("stop_reason")
    except (OSError, ValueError, RecursionError, AttributeError):
        return None
    if status != "finished" or reason not in ("solved", "max_wall_s", "max_env_steps"):
        return None
    if reason == "solved":
        solve_s = summary.get("time_to_solve_s")
        return f"solved in {solve_s:.1f}s" if isinstance(solve_s, (int, float)) else "solved"
    return f"at its budget ({reason})"


PID_WIDTH = 10  # a lock file's pid, right-aligned (Linux pids are at most 7 digits)
HOLDER_WAIT_S = 0.5  # the most a refused taker waits for a new holder to write its pid


def _holder_pid(fd: int) -> str:
    """The pid in a held lock file. A holder writes it just after taking the lock, so a file still empty is
    read again for up to HOLDER_WAIT_S ("?" if it stays empty)."""
    deadline = time.monotonic() + HOLDER_WAIT_S
    while True:
        holder = os.pread(fd, 64, 0).decode(errors="replace").strip()
        if holder or time.monotonic() >= deadline:
            return holder or "?"
        time.sleep(0.01)


def _take_lock(run_dir: Path):
    """The lock file, opened without following a link and only if it is a
    regular file with one name (git's lock files are as careful): a planted
    link or hard link would have us truncate whatever it points at."""
    path = run_dir / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o644)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise RunDirError(
                f"{path}: a symbolic link where qfleet's lock should be; qfleet writes through no links: remove it"
            ) from None
        raise RunDirError(f"{run_dir}: cannot write here ({e.strerror or e})") from None
    try:
        refuse_regular_fd(fd, path, "qfleet's lock")
        os.set_blocking(fd, True)
    except UnsafeFile as e:
        os.close(fd)
        raise RunDirError(f"{e}") from None
    handle = os.fdopen(fd, "r+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder_pid(fd)
        handle.close()
        raise RunDirError(f"{run_dir}: in use by a running qfleet (pid {holder}); stop it first") from None
    try:
        # One write replaces the pid (padded, so a longer earlier one is overwritten whole), then the length is
        # cut: a reader sees the old holder's pid or this one's, never an emptied file.
        record = f"{os.getpid():>{PID_WIDTH}}\n".encode()
        os.pwrite(fd, record, 0)
        os.ftruncate(fd, len(record))
    except OSError as e:
        handle.close()
        raise RunDirError(f"{run_dir}: cannot write here ({e.strerror or e})") from None
    return handle


class RunLock:
    """A held run-directory lock; released on exit from a with block (or by release())."""

    def __init__(self, run_dir: Path, handle):
        self.run_dir, self._handle = run_dir, handle

    def release(self) -> None:
        if self._handle is not None:
            self._handle.close()  # closing drops the flock
            self._handle = None

    def __enter__(self) -> Path:
        return self.run_dir

    def __exit__(self, *exc) -> None:
        self.release()


def lock(run_dir: Path) -> RunLock:
    """Take an existing run_dir's lock; RunDirError if there is no such
    directory, another process holds it, or it holds a link or a special file."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        what = "not a directory" if os.path.lexists(run_dir) else "no such run directory"
        raise RunDirError(f"{run_dir}: {what}")
    handle = _take_lock(run_dir)
    try:
        refuse_links(run_dir)
    except RunDirError:
        handle.close()
        raise
    return RunLock(run_dir, handle)


def _aside_name(run_dir: Path) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    candidate = run_dir.with_name(f"{run_dir.name}.old-{stamp}")
    k = 2
    while candidate.exists():
        candidate = run_dir.with_name(f"{run_dir.name}.old-{stamp}-{k}")
        k += 1
    return candidate


def claim(run_dir: Path, force: bool = False) -> RunLock:
    """Create (or take an empty) run_dir and its lock.

    A directory that holds another run is refused, or with force moved aside
    to RUN_DIR.old-TIMESTAMP (never deleted); one in use is refused either way."""
    run_dir = Path(run_dir)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RunDirError(f"{run_dir}: cannot create the run directory ({e.strerror or e})") from None
    handle = _take_lock(run_dir)
    try:
        refuse_links(run_dir)  # a fresh --out with links planted where the run's files will be
    except RunDirError:
        handle.close()
        raise
    found = holds_a_run(run_dir)
    if not found:
        return RunLock(run_dir, handle)
    if not force:
        handle.close()
        raise RunDirError(
            f"{run_dir}: holds an earlier run ({', '.join(found[:3])}{', ...' if len(found) > 3 else ''}); "
            f"choose another --out, `qfleet resume {run_dir}` to continue it, or --force to move it aside"
        )
    aside = _aside_name(run_dir)
    try:
        run_dir.rename(aside)  # our lock file (still locked) moves with it
        run_dir.mkdir()
    except OSError as e:
        raise RunDirError(f"{run_dir}: cannot move the earlier run aside ({e.strerror or e})") from None
    finally:
        handle.close()
    print(f"qfleet: moved the earlier run in {run_dir} to {aside}", file=sys.stderr, flush=True)
    return RunLock(run_dir, _take_lock(run_dir))


def free_default(base: Path) -> Path:
    """base, or base-2, base-3, ... : the first that does not exist (two trains
    started in the same second get two directories)."""
    candidate, k = base, 2
    while candidate.exists():
        candidate = base.with_name(f"{base.name}-{k}")
        k += 1
    return candidate
