"""Stop requests: Ctrl-C, SIGTERM and SIGHUP end a job cleanly instead of killing it mid-step. More: docs/modules.md."""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TypeVar

T = TypeVar("T")

SIGNALS = tuple(s for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)) if s is not None)


def signals_to_take() -> tuple[signal.Signals, ...]:
    """SIGNALS, less a SIGHUP this process was started ignoring: under
    `nohup` the user asked the command to outlive its terminal, so a closed
    terminal must not stop it (nohup(1) leaves the signal ignored, as the
    shells do for their own background jobs)."""
    hup = getattr(signal, "SIGHUP", None)
    return tuple(s for s in SIGNALS if not (s == hup and signal.getsignal(s) == signal.SIG_IGN))


class StopRequest:
    def __init__(self) -> None:
        self.requested = threading.Event()
        self.hurry = threading.Event()  # a second SIGINT: end faster, still cleanly
        self.signal_name: str | None = None
        self.store_writable = True  # request(..., store_writable=False): the run's store is not to be written
        self._installed: tuple[signal.Signals, ...] = ()  # the signals graceful_stop() gave to this request

    def _on_signal(self, signum, frame) -> None:
        self.set(signal.Signals(signum).name)

    def reinstall(self) -> None:
        """Take the signals back: ray.init installs its own SIGTERM handler
        (sys.exit), which would end the driver without a checkpoint."""
        for s in self._installed:
            signal.signal(s, self._on_signal)

    def is_set(self) -> bool:
        return self.requested.is_set()

    def set(self, name: str = "stop") -> None:
        if self.requested.is_set():
            if not self.hurry.is_set():
                self.hurry.set()
                print(
                    f"\nqfleet: {name} again: stopping now; the final checkpoint is skipped, the last one stays valid",
                    file=sys.stderr,
                    flush=True,
                )
            return
        self.signal_name = name
        self.requested.set()

    def request(self, reason: str, store_writable: bool = True) -> None:
        """A stop the command asks of itself (its run's store out of reach, its
        lease taken over), not a signal: a later one does not hurry it.
        store_writable False: the run's store must not be written any more
        (the final checkpoint's replay snapshots, which shards write there, are skipped)."""
        if not store_writable:
            self.store_writable = False
        if not self.requested.is_set():
            self.signal_name = reason
            self.requested.set()


@contextmanager
def graceful_stop(request: StopRequest | None = None) -> Iterator[StopRequest]:
    """A StopRequest set by the first SIGINT, SIGTERM or SIGHUP; a second one hurries it.
    A SIGHUP ignored when this is entered (`nohup qfleet train ...`) stays ignored.

    Given an existing request (the CLI installs one before Ray starts), that
    one is used and nothing more is installed."""
    if request is not None:
        yield request
        return
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request  # signals reach only the main thread; nothing to install
        return

    request._installed = signals_to_take()
    previous = {s: signal.signal(s, request._on_signal) for s in request._installed}
    try:
        yield request
    finally:
        request._installed = ()
        for s, handler in previous.items():
            signal.signal(s, handler)


@contextmanager
def hangup_held() -> Iterator[None]:
    """SIGHUP blocked in this thread while it starts processes (ray.init):
    they inherit the blocked mask (as Ray's own processes inherit its blocked
    SIGINT), so a terminal that closes hangs up only the driver, which stops
    the job cleanly with a checkpoint, instead of killing Ray's processes
    under it. A hang-up that came meanwhile is delivered once unblocked."""
    hup = getattr(signal, "SIGHUP", None)
    if hup is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    signal.pthread_sigmask(signal.SIG_BLOCK, {hup})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {hup})


class Stopped(Exception):
    """A signal stopped a command while it waited on something outside (a
    cluster's address) before anything of its run had started."""


def interruptible(action: Callable[[], T], stop: StopRequest | None, what: str, poll_s: float = 0.1) -> T:
    """action()'s result, run in a daemon thread and waited on until it ends
    or `stop` is set: a call blocked in C (a gRPC deadline, a socket) does not
    return to Python for a signal, so the signal's handler runs, but the
    command would wait out the call's timeout. Stopped then, naming `what`;
    the thread is left to the process's exit."""
    if stop is None:
        return action()
    results: list[T] = []
    errors: list[BaseException] = []

    def run() -> None:
        try:
            results.append(action())
        except BaseException as e:  # noqa: BLE001 - handed to the waiting thread, which raises it
            errors.append(e)

    worker = threading.Thread(target=run, name=f"qfleet-{what.split()[0]}", daemon=True)
    worker.start()
    while worker.is_alive():
        if stop.is_set():
            raise Stopped(f"stopped by {stop.signal_name or 'a signal'} while {what}")
        worker.join(poll_s)
    if errors:
        raise errors[0]
    return results[0]
