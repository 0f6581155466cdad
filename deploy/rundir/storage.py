"""A run directory on an object store (`--out s3://bucket/prefix`), worked on through a local copy. More: docs/modules.md."""

from __future__ import annotations

import json
import os
import shutil
import socket
import sys
import tempfile
import threading
import time
import uuid
from contextlib import contextmanager
from pathlib import Path

from common import storage, wire
from deploy.rundir.checkpoint import RUN_KIND
from deploy.rundir.layout import LOCK_FILE, RUN_MARKERS, SNAPSHOT_PREFIX, SUMMARY_FILE, RunDirError

SYNC_PERIOD_S = 2.0
LEASE_S = 30.0
POINTER, SUMMARY = "checkpoint/run.msgpack", SUMMARY_FILE
# Uploaded after everything else, in this order: what names other files comes after them.
LAST = (POINTER, SUMMARY)


def _stale(holder: dict, now: float) -> bool:
    renewed = holder.get("renewed")
    if not isinstance(renewed, (int, float)) or now - renewed > LEASE_S:
        return True
    if holder.get("host") == socket.gethostname() and isinstance(holder.get("pid"), int):
        try:
            os.kill(holder["pid"], 0)
        except ProcessLookupError:
            return True  # its process is gone: a SIGKILLed run on this machine
        except PermissionError:
            return False
    return False


class Lease:
    """The object-store lock of one run prefix, held by this process."""

    def __init__(self, uri: str):
        self.uri = uri
        self.location = storage.join(uri, LOCK_FILE)
        self.token = uuid.uuid4().hex

    def _body(self) -> bytes:
        return json.dumps(
            {"token": self.token, "host": socket.gethostname(), "pid": os.getpid(), "renewed": time.time()}
        ).encode()

    def acquire(self) -> None:
        for _ in range(3):
            if storage.create_exclusive(self.location, self._body()):
                return
            try:
                holder = self._holder()
            except FileNotFoundError:
                continue  # released meanwhile: try again
            except ValueError:
                holder = {}  # not a lease this code wrote: its age is unknown, so stale
            except OSError as e:  # the store did not answer: a live lease must not be taken for a dead one
                raise RunDirError(f"{self.uri}: cannot read its lock ({type(e).__name__}: {e})") from None
            if _stale(holder, time.time()):
                storage.remove(self.location)
                continue
            age = time.time() - holder["renewed"]
            raise RunDirError(
                f"{self.uri}: in use by a running qfleet (pid {holder.get('pid', '?')} on {holder.get('host', '?')}, "
                f"its lease renewed {age:.0f} s ago); stop it first"
            )
        raise RunDirError(f"{self.uri}: could not take the run's lock (another process keeps taking it)")

    def _holder(self) -> dict:
        holder = json.loads(storage.read_bounded(self.location, 4096, "a lock"))
        if not isinstance(holder, dict):
            raise ValueError("not a JSON object")
        return holder

    def renew(self) -> None:
        """Renew, if the lease is still ours; LeaseLost if another process
        took it over (ours ran out: the store was out of reach too long)."""
        try:
            token = self._holder().get("token")
        except FileNotFoundError:
            token = None
        if token != self.token:
            raise LeaseLost(
                f"{self.uri}: another process took over this run's lease (ours was not renewed for {LEASE_S:.0f} s)"
            )
        storage.write_bytes(self.location, self._body())

    def release(self) -> None:
        try:
            if self._holder().get("token") == self.token:
                storage.remove(self.location)
        except (OSError, ValueError):
            pass


class LeaseLost(RuntimeError):
    """The run's lease is held by another process now."""


class Mirror:
    """Uploads what changed in a local run directory to its URI."""

    def __init__(self, uri: str, local: Path, known: set[str] | None = None):
        self.uri, self.local = uri, local
        self._sent: dict[str, tuple[int, int]] = {}  # name -> (size, mtime_ns) last uploaded
        self._remote = set(known or ())  # names the store holds that this mirror owns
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

    def sync(self) -> None:
        with self._lock:
            pointer = self._pointer()
            here = self._local_files()
            for name in sorted(n for n, sig in here.items() if self._sent.get(n) != sig and n not in LAST):
                self._upload(name, here[name])
            # The checkpoint's pointer only once the learner file it names is in the store.
            if pointer is not None and self._sent.get(POINTER) != pointer[0] and pointer[2] in self._remote:
                storage.write_bytes(storage.join(self.uri, POINTER), pointer[1])
                self._sent[POINTER], self._named = pointer[0], pointer[2]
                self._remote.add(POINTER)
            if SUMMARY in here and self._sent.get(SUMMARY) != here[SUMMARY]:
                self._upload(SUMMARY, here[SUMMARY])
            # Removals last, never the learner file the store's pointer names.
            for name in sorted(self._remote - set(here) - {self._named, POINTER}):
                storage.remove(storage.join(self.uri, name))
                self._remote.discard(name)
                self._sent.pop(name, None)

    def _upload(self, name: str, signature: tuple[int, int]) -> None:
        try:
            storage.put_file(self.local / name, storage.join(self.uri, name))
        except FileNotFoundError:
            return  # replaced between the listing and the upload: the next sync sends it
        self._sent[name] = signature
        self._remote.add(name)


class RemoteRun:
    """A leased run prefix and its local copy; `with` yields the local directory."""

    def __init__(self, uri: str, lease: Lease, local: Path, mirror: Mirror):
        self.uri, self.lease, self.local, self.mirror = uri, lease, local, mirror
        self.problem: str | None = None  # set: the run's files did not all reach the store (the command exits 1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="qfleet-run-sync", daemon=True)

    def _loop(self) -> None:
        last_renewal = time.monotonic()
        while not self._stop.wait(SYNC_PERIOD_S):
            if time.monotonic() - last_renewal >= LEASE_S / 3:
                try:
                    self.lease.renew()
                    last_renewal = time.monotonic()
                except LeaseLost as e:
                    self.problem = str(e)
                    print(f"qfleet: {e}; no more uploads from this process", file=sys.stderr, flush=True)
                    return
                except Exception as e:  # noqa: BLE001 - the store may be out of reach a while: tried again next period
                    self.mirror.last_error = f"{type(e).__name__}: {e}"
            try:
                self.mirror.sync()
            except Exception as e:  # noqa: BLE001 - as above; the final sync says whether it caught up
                self.mirror.last_error = f"{type(e).__name__}: {e}"

    def __enter__(self) -> Path:
        self._thread.start()
        return self.local

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        try:
            if self.problem is None:
                self.mirror.sync()
        except Exception as e:  # noqa: BLE001 - the run's files are still in the local copy: say where
            self.problem = f"could not upload the run to {self.uri} ({type(e).__name__}: {str(e)[:200]})"
        finally:
            if self.problem is not None:
                kept = Path(tempfile.gettempdir()) / f"qfleet-unsynced-{uuid.uuid4().hex[:8]}"
                shutil.copytree(self.local, kept, dirs_exist_ok=True)
                self.problem += f"; its files are in {kept}"
                print(f"qfleet: {self.problem}", file=sys.stderr, flush=True)
            self.lease.release()
            shutil.rmtree(self.local, ignore_errors=True)


def _run_files(uri: str) -> dict[str, int]:
    return {n: size for n, size in storage.listdir(uri).items() if n != LOCK_FILE}


def _holds_a_run(names) -> list[str]:
    tops = {n.split("/", 1)[0] for n in names}
    return sorted(t for t in tops if t in RUN_MARKERS or t.startswith(SNAPSHOT_PREFIX))


def _new_local() -> Path:
    return Path(tempfile.mkdtemp(prefix="qfleet-run-"))


def claim_remote(uri: str, force: bool = False) -> RemoteRun:
    """An empty prefix for a new run, leased; RunDirError if it holds a run or is in use."""
    lease = Lease(uri)
    lease.acquire()
    try:
        found = _holds_a_run(_run_files(uri))
        if found:
            hint = "" if not force else " (--force cannot move a run aside on an object store)"
            raise RunDirError(
                f"{uri}: holds an earlier run ({', '.join(found[:3])}{', ...' if len(found) > 3 else ''}); "
                f"choose another --out, or `qfleet resume {uri}` to continue it{hint}"
            )
    except BaseException:
        lease.release()
        raise
    local = _new_local()
    return RemoteRun(uri, lease, local, Mirror(uri, local))


def _pull(uri: str, local: Path, names) -> None:
    for name in names:
        storage.get_file(storage.join(uri, name), local / name)


def lock_remote(uri: str, with_snapshots: bool = False) -> RemoteRun:
    """A run to resume: leased, and its files (replay snapshots aside: Ray's
    shards read those from the store; a --local run's, `with_snapshots`,
    are its own files) pulled into a local copy."""
    lease = Lease(uri)
    lease.acquire()
    local = _new_local()
    try:
        names = [n for n in _run_files(uri) if with_snapshots or not n.startswith(SNAPSHOT_PREFIX)]
        if not names:
            raise RunDirError(f"{uri}: holds no run (nothing under this prefix)")
        _pull(uri, local, names)
    except BaseException:
        lease.release()
        shutil.rmtree(local, ignore_errors=True)
        raise
    mirror = Mirror(uri, local, known=set(names))
    mirror._sent = mirror._local_files()  # what was just pulled is what the store holds
    pointer = mirror._pointer()
    mirror._named = pointer[2] if pointer else None
    return RemoteRun(uri, lease, local, mirror)


@contextmanager
def local_copy(uri: str, what: str = "run", only: tuple[str, ...] | None = None):
    """A read-only local copy of the run (or of every run under the prefix),
    replay snapshots and tensorboard files left out (`only`: just the files
    with these names); removed afterwards."""
    names = [
        n
        for n in _run_files(uri)
        if not n.split("/")[-1].startswith(SNAPSHOT_PREFIX)
        and "/tb/" not in f"/{n}"
        and (only is None or n.split("/")[-1] in only)
    ]
    if not names:
        raise RunDirError(f"{uri}: holds no {what} (nothing under this prefix)")
    local = _new_local()
    try:
        _pull(uri, local, names)
        yield local
    finally:
        shutil.rmtree(local, ignore_errors=True)
