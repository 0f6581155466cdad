"""A run directory on an object store (`--out s3://bucket/prefix`), worked on through a local copy. More: docs/modules.md."""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Collection, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Protocol

from common import storage, wire
from common.config import RunConfig
from common.errors import RefusedInput
from deploy.rundir import best_policy
from deploy.rundir.checkpoint import LEARNER_FILE, RUN_KIND, read_config
from deploy.rundir.layout import (
    BEST_POLICY_FILE,
    CONFIG_FILE,
    LOCK_FILE,
    METRICS_FILE,
    RUN_MARKERS,
    SESSION_FILE,
    SNAPSHOT_PREFIX,
    SUMMARY_FILE,
    TENSORBOARD_DIR,
    RunDirError,
)
from deploy.rundir.session import process_alive

SYNC_PERIOD_S = 2.0
LEASE_S = 30.0
# After a signal asked the command to stop, how long any one store call may
# still wait: a final upload to a store that answers takes well under it.
SIGNALLED_WAIT_S = 5.0
POINTER, SUMMARY = "checkpoint/run.msgpack", SUMMARY_FILE
# Uploaded after everything else, in this order: what names other files comes after them.
LAST = (POINTER, SUMMARY)

# The files of a run directory a local copy may hold, by their layout name (a
# pattern for the learner files, the snapshots and the event files), each
# with the most bytes it may have; an object under the prefix that is none of
# them (a stray upload, an export's output) is never pulled.
LEARNER = "checkpoint/learner-N.msgpack"
SNAPSHOT = f"{SNAPSHOT_PREFIX}N.msgpack"
EVENTS = f"{TENSORBOARD_DIR}/*"
MAX_BYTES = {
    CONFIG_FILE: 16 << 20,
    SUMMARY_FILE: 16 << 20,
    SESSION_FILE: 4 << 20,
    METRICS_FILE: 1 << 30,
    BEST_POLICY_FILE: best_policy.MAX_BYTES,
    POINTER: 64 << 20,
    LEARNER: 4 << 30,
    SNAPSHOT: 64 << 30,
    EVENTS: 1 << 30,
}
_SNAPSHOT = re.compile(re.escape(SNAPSHOT_PREFIX) + r"[0-9]{1,6}\.msgpack")
# What each reader reads, and nothing more.
POLICY_FILES = (CONFIG_FILE, SUMMARY_FILE, BEST_POLICY_FILE, POINTER, LEARNER)  # eval, export
PLOT_FILES = (METRICS_FILE, CONFIG_FILE, SUMMARY_FILE)
RUNS_FILES = (SUMMARY_FILE, CONFIG_FILE, POINTER)  # of each run directly under the prefix
RESUME_FILES = (CONFIG_FILE, SUMMARY_FILE, METRICS_FILE, BEST_POLICY_FILE, SESSION_FILE, POINTER, LEARNER)


def layout_name(name: str) -> str | None:
    """The layout name (a key of MAX_BYTES) of `name`, a path in a run directory; None for anything else."""
    if name in (CONFIG_FILE, SUMMARY_FILE, SESSION_FILE, METRICS_FILE, BEST_POLICY_FILE, POINTER):
        return name
    folder, _, rest = name.partition("/")
    if folder == "checkpoint" and LEARNER_FILE.fullmatch(rest):
        return LEARNER
    if _SNAPSHOT.fullmatch(name):
        return SNAPSHOT
    if folder == TENSORBOARD_DIR and rest and "/" not in rest:
        return EVENTS
    return None


# -- the lease ----------------------------------------------------------------
#
# One object per holder: RUN/.qfleet.lock.N, generation N, created only if
# absent (S3's conditional PUT). Whoever holds the highest generation holds
# the run; taking over a stale holder of N means creating N+1, so of two
# takers exactly one wins. The highest generation is never removed (a
# release marks it released), so a paused holder of a lower one always finds
# that it lost, at its next renewal. RUN/.qfleet.lock, an earlier qfleet's
# single lease, reads as generation 0.

_GENERATION = re.compile(re.escape(LOCK_FILE) + r"\.([0-9]{1,18})")


def lock_generation(name: str) -> int | None:
    """The lease generation an object's name holds, None if it is no lease."""
    if name == LOCK_FILE:
        return 0
    found = _GENERATION.fullmatch(name)
    return int(found.group(1)) if found else None


def _alive_here(holder: dict) -> bool | None:
    """Whether the holder's process lives, if it ran on this host (None: another host's, or unknown)."""
    pid = holder.get("pid")
    if holder.get("host") != socket.gethostname() or type(pid) is not int or pid <= 0:
        return None
    created = holder.get("pid_created")
    if isinstance(created, (int, float)) and not isinstance(created, bool):
        return process_alive(pid, float(created)) is not None  # a reused pid is not the holder
    try:  # a lease of an earlier qfleet: the pid alone
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _stale(holder: dict, now: float) -> bool:
    if holder.get("released") is True:
        return True
    alive = _alive_here(holder)
    if alive is not None:
        return not alive  # on this host the process is asked: a paused driver is alive, however long ago it renewed
    renewed = holder.get("renewed")
    return not isinstance(renewed, (int, float)) or now - renewed > LEASE_S


def _process_created() -> float | None:
    try:
        import psutil

        return psutil.Process().create_time()
    except Exception:  # noqa: BLE001 - the pid alone still identifies the holder
        return None


class Lease:
    """The object-store lock of one run prefix, held by this process."""

    def __init__(self, uri: str):
        self.uri = uri
        self.token = uuid.uuid4().hex
        self.generation: int | None = None  # held: the generation of our lease object

    def _location(self, generation: int) -> str:
        return storage.join(self.uri, LOCK_FILE if generation == 0 else f"{LOCK_FILE}.{generation}")

    def _body(self) -> bytes:
        return json.dumps(
            {
                "token": self.token,
                "host": socket.gethostname(),
                "pid": os.getpid(),
                "pid_created": _process_created(),
                "renewed": time.time(),
            }
        ).encode()

    def _generations(self) -> list[int]:
        names = storage.listdir(self.uri, maxdepth=1)
        return sorted(g for g in map(lock_generation, names) if g is not None)

    def _holder(self, generation: int) -> dict:
        holder = json.loads(storage.read_bounded(self._location(generation), 4096, "a lock"))
        if not isinstance(holder, dict):
            raise ValueError("not a JSON object")
        return holder

    def acquire(self) -> None:
        for _ in range(3):
            generations = self._generations()
            top = generations[-1] if generations else 0
            if generations:
                try:
                    holder = self._holder(top)
                except FileNotFoundError:
                    continue  # an earlier qfleet's lease, released meanwhile: look again
                except storage.StorageError as e:  # no answer in time (a ValueError too): never taken for stale
                    raise RunDirError(f"{self.uri}: cannot read its lock ({e})") from None
                except ValueError:
                    holder = {}  # not a lease this code wrote: its age is unknown, so stale
                except OSError as e:  # the store did not answer: a live lease must not be taken for a dead one
                    raise RunDirError(f"{self.uri}: cannot read its lock ({type(e).__name__}: {e})") from None
                if not _stale(holder, time.time()):
                    renewed = holder.get("renewed")
                    age = (
                        f"{time.time() - renewed:.0f} s ago"
                        if isinstance(renewed, (int, float))
                        else "at an unknown time"
                    )
                    raise RunDirError(
                        f"{self.uri}: in use by a running qfleet (pid {holder.get('pid', '?')} on "
                        f"{holder.get('host', '?')}, its lease renewed {age}); stop it first"
                    )
            ours = top + 1
            if not storage.create_exclusive(self._location(ours), self._body()):
                continue  # another process took this generation first: seen, live, on the next look
            now = self._generations()
            if now[-1] != ours:  # a generation above ours already (ours was one a takeover had cleared): not ours
                self._forget(ours)
                continue
            self.generation = ours
            for old in (g for g in now if g < ours):  # no longer anyone's; a paused holder of one learns it lost
                self._forget(old)
            return
        raise RunDirError(f"{self.uri}: could not take the run's lock (another process keeps taking it)")

    def _forget(self, generation: int) -> None:
        try:
            storage.remove(self._location(generation))
        except Exception:  # noqa: BLE001 - a leftover lower generation holds nothing: the next takeover clears it
            pass

    def renew(self) -> None:
        """Renew, if the lease is still ours; LeaseLost if another process
        took it over (ours ran out: the store was out of reach too long, or
        this process was paused)."""
        generations = self._generations()
        if self.generation is None or self.generation not in generations or generations[-1] != self.generation:
            raise LeaseLost(
                f"{self.uri}: another qfleet took over this run's lease (ours was not renewed for {LEASE_S:.0f} s)"
            )
        storage.write_bytes(self._location(self.generation), self._body())

    def release(self) -> None:
        """Mark our lease released (kept, not removed: see above), if it is still the highest."""
        if self.generation is None:
            return
        try:
            generations = self._generations()
            if generations and generations[-1] == self.generation:
                body = {"token": self.token, "released": True, "renewed": time.time()}
                storage.write_bytes(self._location(self.generation), json.dumps(body).encode())
        except Exception:  # noqa: BLE001 - a lease not marked runs out by itself (LEASE_S, or its pid gone)
            pass
        self.generation = None


class LeaseLost(RuntimeError):
    """The run's lease is held by another process now."""


# -- the mirror ---------------------------------------------------------------


class Mirror:
    """Uploads what changed in a local run directory to its URI."""

    def __init__(self, uri: str, local: Path, known: Collection[str] = ()):
        self.uri, self.local = uri, local
        self._sent: dict[str, tuple[int, int]] = {}  # name -> (size, mtime_ns) last uploaded
        self._remote = set(known)  # names the store holds that this mirror owns
        self._named: str | None = None  # the learner file the store's pointer names: never removed
        self._lock = threading.Lock()
        self.last_error: str | None = None  # the latest failed sync or renewal, for a debugger; the final sync decides

    def _local_files(self) -> dict[str, tuple[int, int]]:
        found = {}
        for path in self.local.rglob("*"):
            if not path.is_file() or path.name.startswith("."):  # atomic writes' temporaries
                continue
            try:
                st = path.stat()
            except FileNotFoundError:
                continue  # renamed over meanwhile
            found[path.relative_to(self.local).as_posix()] = (st.st_size, st.st_mtime_ns)
        return found

    def _pointer(self) -> tuple[tuple[int, int], bytes, str] | None:
        """checkpoint/run.msgpack as it is now: (its signature, its bytes, the
        learner file it names), read before the listing, so that a checkpoint
        written meanwhile cannot pair a new pointer with an old listing."""
        path = self.local / POINTER
        try:
            st = path.stat()
            data = path.read_bytes()
            learner = wire.require(wire.decode(data, RUN_KIND), "learner_file", str, RUN_KIND)
        except (OSError, wire.WireError):
            return None  # none yet, or replaced mid-read: the next sync
        return (st.st_size, st.st_mtime_ns), data, f"checkpoint/{learner}"

    def sync(self, on_progress: Callable[[], None] | None = None) -> None:
        with self._lock:
            pointer = self._pointer()
            here = self._local_files()
            for name in sorted(n for n, sig in here.items() if self._sent.get(n) != sig and n not in LAST):
                self._upload(name, here[name], on_progress)
            # The checkpoint's pointer only once the learner file it names is in the store.
            if pointer is not None and self._sent.get(POINTER) != pointer[0] and pointer[2] in self._remote:
                storage.write_bytes(storage.join(self.uri, POINTER), pointer[1])
                self._sent[POINTER], self._named = pointer[0], pointer[2]
                self._remote.add(POINTER)
            if SUMMARY in here and self._sent.get(SUMMARY) != here[SUMMARY]:
                self._upload(SUMMARY, here[SUMMARY], on_progress)
            # Removals last, never the learner file the store's pointer names.
            for name in sorted(self._remote - set(here) - {self._named, POINTER}):
                storage.remove(storage.join(self.uri, name))
                self._remote.discard(name)
                self._sent.pop(name, None)

    def _upload(self, name: str, signature: tuple[int, int], on_progress: Callable[[], None] | None) -> None:
        try:
            storage.put_file(self.local / name, storage.join(self.uri, name), on_progress)
        except FileNotFoundError:
            return  # replaced between the listing and the upload: the next sync sends it
        self._sent[name] = signature
        self._remote.add(name)


# -- a run held on the store ----------------------------------------------------


class Stopper(Protocol):
    """What a RemoteRun needs of the command's stop request (deploy/job/process/signals.py's StopRequest)."""

    requested: threading.Event
    hurry: threading.Event

    def request(self, reason: str, store_writable: bool = True) -> None: ...


class RemoteRun:
    """A leased run prefix and its local copy; `with` yields the local directory.

    The store may be out of reach for `grace_s`: past it the run is stopped
    (`stop.request`), as it is when another process takes the lease over; the
    local copy is then kept, named in one line, and `problem` says why (the
    command exits 1)."""

    def __init__(
        self,
        uri: str,
        lease: Lease,
        local: Path,
        mirror: Mirror,
        stop: Stopper | None = None,
        grace_s: float | None = None,
    ):
        self.uri, self.lease, self.local, self.mirror = uri, lease, local, mirror
        self.stop = stop
        self.grace_s = grace_s if grace_s is not None else RunConfig().storage_grace_s
        self.problem: str | None = None  # set: the run's files did not all reach the store (the command exits 1)
        self.kept: Path | None = None  # where the local copy was kept, when there is a problem
        self._resumable = True  # whether the kept copy's message says how to go on (not after a takeover)
        self._asked_stop = False
        self._closing = False
        # The store's health: failing since (a pass failed, none has worked
        # since), and a pass waiting on it since (its start or its last progress).
        self._failing_since: float | None = None
        self._waiting_since: float | None = None
        self._renewed = time.monotonic()
        self._quit = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="qfleet-run-sync", daemon=True)
        self._checks = ExitStack()

    # The store's health, as every waiting store call of this process asks it.

    def out_of_reach_s(self) -> float:
        since = [t for t in (self._failing_since, self._waiting_since) if t is not None]
        return time.monotonic() - min(since) if since else 0.0

    def _give_up(self, waited: float) -> str | None:
        if self.problem is None and self.out_of_reach_s() > self.grace_s:
            self._stop_run(f"{self.uri}: the store did not answer for {self.grace_s:.0f} s, so the run stopped")
        if self.problem is not None and self._asked_stop:
            return self.problem.partition(": ")[2] or self.problem
        if self._closing and threading.current_thread() is self._thread:
            return "closing"  # the final sync, in the command's thread, does this pass's work
        if self.stop is not None and self.stop.hurry.is_set():
            return "the command is stopping now"
        if self.stop is not None and self.stop.requested.is_set() and waited > SIGNALLED_WAIT_S:
            return f"no answer within {SIGNALLED_WAIT_S:.0f} s while the command stops"
        return None

    def _stop_run(self, problem: str, resumable: bool = True) -> None:
        if self.problem is not None:
            return
        self.problem, self._resumable = problem, resumable
        self._asked_stop = True
        if self.stop is not None:
            # The store is not to be written any more (out of reach, or another driver's now): the job's
            # final checkpoint stays in the local copy, and its shards write no snapshot to the store.
            self.stop.request("storage", store_writable=False)

    def _progress(self) -> None:
        if self._waiting_since is not None:
            self._waiting_since = time.monotonic()

    def _sync_pass(self, final: bool = False) -> None:
        """Renew the lease when due, then upload what changed; a failure is
        remembered (the store is failing since) and, for the final pass, raised."""
        started = time.monotonic()
        self._waiting_since = started
        try:
            if final or started - self._renewed >= LEASE_S / 3:  # the final pass too: a taker's files stay theirs
                self.lease.renew()
                self._renewed = time.monotonic()
            self.mirror.sync(self._progress)
        except LeaseLost as e:
            self._stop_run(f"{e}; this process stopped its run", resumable=False)
        except Exception as e:  # noqa: BLE001 - the store may be out of reach a while: tried again next period
            self.mirror.last_error = f"{type(e).__name__}: {e}"
            if self._failing_since is None and (final or not self._closing):  # a pass closed early did not fail
                self._failing_since = started
            if final:
                raise
        else:
            self._failing_since = None
        finally:
            self._waiting_since = None
        self._give_up(0.0)  # a store failing fast (refused connections) is out of reach too

    def _loop(self) -> None:
        while not self._quit.wait(SYNC_PERIOD_S) and self.problem is None:
            self._sync_pass()

    def __enter__(self) -> Path:
        self._checks.enter_context(storage.give_up_when(self._give_up))
        self._thread.start()
        return self.local

    def __exit__(self, *exc) -> None:
        stalled_s = self.out_of_reach_s()
        self._closing = True
        self._quit.set()
        self._thread.join()  # its pass, if one waits, gives up at once
        if stalled_s > 0:  # the final pass goes on from the pass it replaces: the store's grace is not renewed
            self._failing_since = time.monotonic() - stalled_s
        signalled = self.stop is not None and self.stop.requested.is_set() and not self._asked_stop
        if self.problem is None and signalled and stalled_s > SIGNALLED_WAIT_S:  # asked to end now: not waited on again
            self.problem = f"could not upload the run's last files to {self.uri} (no answer for {stalled_s:.0f} s)"
        try:
            if self.problem is None:
                self._sync_pass(final=True)
        except Exception as e:  # noqa: BLE001 - the run's files are still in the local copy: say where
            if self.problem is None:
                self.problem = f"could not upload the run to {self.uri} ({_first_line(e)})"
        finally:
            if self.problem is None:
                self.lease.release()
                shutil.rmtree(self.local, ignore_errors=True)
            else:  # the lease is left to run out (LEASE_S, or at once here: its pid is gone)
                self.kept = _keep(self.local, self.uri)
                print(f"qfleet: {self.problem}; {self._where_kept()}", file=sys.stderr, flush=True)
            self._checks.close()

    def _where_kept(self) -> str:
        if not self._resumable:
            return f"its files are in {self.kept}"
        return (
            f"its checkpoint and summary are kept in {self.kept}; once the store answers, `qfleet resume {self.uri}` "
            f"goes on from the checkpoint the store has (to go on from the kept one, copy its files to {self.uri} first)"
        )


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0][:200]


def _keep(local: Path, uri: str) -> Path:
    """The local copy moved to a name that says whose it is (in the same temporary folder, private as it was)."""
    slug = re.sub(r"[^A-Za-z0-9]+", "-", uri.partition("://")[2]).strip("-")[:48]
    kept = Path(tempfile.mkdtemp(prefix=f"qfleet-kept-{slug}-", dir=local.parent))
    try:
        os.replace(local, kept)  # over the empty directory just made: atomic
    except OSError:
        kept.rmdir()
        return local
    return kept


# -- what the commands call -----------------------------------------------------


def _run_files(uri: str) -> dict[str, int]:
    return {n: size for n, size in storage.listdir(uri).items() if lock_generation(n) is None}


def _holds_a_run(names) -> list[str]:
    tops = {n.split("/", 1)[0] for n in names}
    return sorted(t for t in tops if t in RUN_MARKERS or t.startswith(SNAPSHOT_PREFIX))


def _new_local() -> Path:
    return Path(tempfile.mkdtemp(prefix="qfleet-run-"))  # 0700: the run's files are this user's


@contextmanager
def _within(grace_s: float | None) -> Iterator[None]:
    """Every store call of the block given up after grace_s (None: each keeps its own deadline)."""
    if grace_s is None:
        yield
        return
    reason = f"the store did not answer within {grace_s:.0f} s"
    with storage.give_up_when(lambda waited: reason if waited > grace_s else None):
        yield


def claim_remote(uri: str, force: bool = False, stop: Stopper | None = None, grace_s: float | None = None) -> RemoteRun:
    """An empty prefix for a new run, leased; RunDirError if it holds a run or
    is in use. grace_s: how long the store may be out of reach, now and while
    the run goes on (default run.storage_grace_s's); stop: what is asked to stop
    the run when it is out of reach longer, or the lease is lost."""
    lease = Lease(uri)
    with _within(grace_s):
        lease.acquire()
        try:
            found = _holds_a_run(_run_files(uri))
            if found:
                hint = "" if not force else " (--force cannot move a run aside on an object store)"
                raise RunDirError(
                    f"{uri}: holds an earlier run ({', '.join(found[:3])}{', ...' if len(found) > 3 else ''}); "
                    f"choose another --out, or `qfleet resume {uri}` to continue it{hint}"
                )
            local = _new_local()
        except BaseException:
            lease.release()
            raise
    return RemoteRun(uri, lease, local, Mirror(uri, local), stop, grace_s)


def _wanted(uri: str, names: dict[str, int], files: Collection[str], depth: int = 0) -> dict[str, int]:
    """The names (and sizes) of `names` that are `files` of the layout, in a
    run directory `depth` folders below the prefix; RunDirError naming one
    larger than its kind can be, or all together larger than the disk has room for."""
    wanted = {}
    for name, size in names.items():
        parts = name.split("/", depth)
        kind = layout_name(parts[-1]) if len(parts) > depth else None
        if kind is None or kind not in files:
            continue
        if size > MAX_BYTES[kind]:
            raise RunDirError(
                f"{storage.join(uri, name)}: {size:,} bytes, larger than a run's {kind} can be "
                f"({MAX_BYTES[kind]:,} bytes at most); refused, nothing was copied"
            )
        wanted[name] = size
    free = shutil.disk_usage(tempfile.gettempdir()).free
    if sum(wanted.values()) > 0.9 * free:
        raise RunDirError(
            f"{uri}: its files take {sum(wanted.values()):,} bytes, more than {tempfile.gettempdir()} has room "
            f"for ({free:,} bytes free); set TMPDIR to a larger disk"
        )
    return wanted


def _pull(uri: str, local: Path, wanted: dict[str, int], depth: int = 0) -> None:
    for name, size in wanted.items():
        target = local / name
        storage.get_file(storage.join(uri, name), target, size)
        kind = layout_name(name.split("/", depth)[-1])
        if kind is not None and target.stat().st_size > MAX_BYTES[kind]:  # replaced by a larger one since the listing
            raise RunDirError(f"{storage.join(uri, name)}: larger than a run's {kind} can be; refused")


def _grace_of(local: Path) -> float | None:
    """run.storage_grace_s of the run's config.json (None where it cannot be read: the resume refuses it later)."""
    try:
        return read_config(local).run.storage_grace_s
    except (RefusedInput, OSError):
        return None


def lock_remote(uri: str, with_snapshots: bool = False, stop: Stopper | None = None) -> RemoteRun:
    """A run to resume: leased, and its files (replay snapshots aside: Ray's
    shards read those from the store; a --local run's, `with_snapshots`,
    are its own files) pulled into a local copy. stop: as for claim_remote;
    the grace period is the run's own run.storage_grace_s."""
    lease = Lease(uri)
    lease.acquire()
    local = None
    try:
        local = _new_local()
        names = _run_files(uri)
        if not names:
            raise RunDirError(f"{uri}: holds no run (nothing under this prefix)")
        wanted = _wanted(uri, names, RESUME_FILES + ((SNAPSHOT,) if with_snapshots else ()))
        if not wanted:
            raise RunDirError(f"{uri}: holds no run (no run directory's files under this prefix)")
        _pull(uri, local, wanted)
    except BaseException:
        lease.release()
        if local is not None:
            shutil.rmtree(local, ignore_errors=True)
        raise
    mirror = Mirror(uri, local, known=set(wanted))
    mirror._sent = mirror._local_files()  # what was just pulled is what the store holds
    pointer = mirror._pointer()
    mirror._named = pointer[2] if pointer else None
    return RemoteRun(uri, lease, local, mirror, stop, _grace_of(local))


@contextmanager
def local_copy(uri: str, files: Collection[str] = POLICY_FILES, what: str = "run", depth: int = 0):
    """A read-only local copy of the run's `files` (depth 1: of every run
    directly under the prefix), removed afterwards."""
    names = _run_files(uri)
    wanted = _wanted(uri, names, files, depth)
    if not wanted:
        held = "nothing under this prefix" if not names else "no run directory's files under this prefix"
        raise RunDirError(f"{uri}: holds no {what} ({held})")
    local = _new_local()
    try:
        _pull(uri, local, wanted, depth)
        yield local
    finally:
        shutil.rmtree(local, ignore_errors=True)
