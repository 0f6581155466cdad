"""Stop requests: Ctrl-C, SIGTERM and SIGHUP end a job cleanly instead of killing it mid-step. More: docs/modules.md."""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

SIGNALS = tuple(s for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)) if s is not None)


class StopRequest:
    def __init__(self) -> None:
        self.requested = threading.Event()
        self.hurry = threading.Event()  # a second SIGINT: end faster, still cleanly
        self.signal_name: str | None = None
        self._installed = False

    def _on_signal(self, signum, frame) -> None:
        self.set(signal.Signals(signum).name)

    def reinstall(self) -> None:
        """Take the signals back: ray.init installs its own SIGTERM handler
        (sys.exit), which would end the driver without a checkpoint."""
        if self._installed:
            for s in SIGNALS:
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


@contextmanager
def graceful_stop(request: StopRequest | None = None) -> Iterator[StopRequest]:
    """A StopRequest set by the first SIGINT, SIGTERM or SIGHUP; a second one hurries it.

    Given an existing request (the CLI installs one before Ray starts), that
    one is used and nothing more is installed."""
    if request is not None:
        yield request
        return
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request  # signals reach only the main thread; nothing to install
        return

    previous = {s: signal.signal(s, request._on_signal) for s in SIGNALS}
    request._installed = True
    try:
        yield request
    finally:
        request._installed = False
        for s, handler in previous.items():
            signal.signal(s, handler)
