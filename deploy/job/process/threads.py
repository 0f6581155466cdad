"""`WatchedThread`: a daemon thread whose failure is kept, not lost. More: docs/modules.md."""

from __future__ import annotations

import threading
import traceback
from collections.abc import Callable


class WatchedThread(threading.Thread):
    def __init__(self, target: Callable[[], object], name: str):
        super().__init__(name=name, daemon=True)
        self._loop = target
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._loop()
        except BaseException as e:  # kept for the owner, who raises it where it is seen
            traceback.print_exc()  # the stack, where it happened (a worker's log reaches the driver)
            self.error = e
