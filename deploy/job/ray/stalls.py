"""Components that stop answering: one stats call in flight per actor, how long each has been silent, and what to do about it (name it, restart it once, fail the run)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import ray
from ray.exceptions import RayActorError

from deploy.job.errors import JobError

# Past this many times run.stall_s without an answer, a component is restarted (once); silent that long again, the run fails.
STALL_LIMIT = 3.0


class Calls:
    """One call of a method in flight per actor, with when it was asked. A
    silent actor is not asked again each tick (its calls would pile up in
    Ray), and its silence is measured from the call it never answered; a
    call asked in an earlier tick is checked without waiting, so one hung
    actor does not slow every poll by the timeout."""

    def __init__(self, count: int):
        self._pending: list[tuple[Any, float] | None] = [None] * count
        # Whether each actor's process has answered once: a process still in its
        # constructor (a shard restoring a large snapshot) is starting, not silent.
        self._answered = [False] * count

    def gather(self, actors: Sequence[Any], method: str, last: list[dict], timeout_s: float) -> list[dict]:
        """Each actor's answer, or its last one known where it has none now (the same object: no answer)."""
        now = time.monotonic()
        fresh = []
        for i, actor in enumerate(actors):
            if self._pending[i] is None:
                ref = getattr(actor, method).remote()
                self._pending[i] = (ref, now)
                fresh.append(ref)
        ready = set(ray.wait(fresh, num_returns=len(fresh), timeout=timeout_s)[0]) if fresh else set()
        older = [p[0] for p in self._pending if p is not None and p[1] < now]
        if older:
            ready |= set(ray.wait(older, num_returns=len(older), timeout=0)[0])
        out = []
        for i, previous in enumerate(last):
            pending = self._pending[i]
            assert pending is not None, "every actor was asked above"
            if pending[0] not in ready:
                out.append(previous)
                continue
            self._pending[i] = None
            try:
                out.append(ray.get(pending[0]))
                self._answered[i] = True
            except RayActorError:  # its process died: Ray restarts it, the next call asks the new one
                out.append(previous)
        return out

    def silent_s(self, i: int, now: float | None = None) -> float:
        """Seconds actor i has left its call unanswered (0: it answered the last
        one, or its process has not answered once yet: it is starting)."""
        pending = self._pending[i]
        if pending is None or not self._answered[i]:
            return 0.0
        return (time.monotonic() if now is None else now) - pending[1]

    def forget(self, i: int) -> None:
        """Drop actor i's call (its process was replaced): the next gather asks the new one, starting again."""
        self._pending[i] = None
        self._answered[i] = False


@dataclass
class StallWatch:
    """Which components are stalled, and the action each calls for: named on
    the progress line past `stall_s`, restarted past STALL_LIMIT * stall_s,
    and a failed run if one stalls that long again before it recovered (it
    recovers by answering for STALL_LIMIT * stall_s after its restart)."""

    stall_s: float
    restart: Callable[[str], None]  # kills the named component's process so that Ray starts it again
    # component -> [when (monotonic) it was restarted, its longest silence since]
    restarted: dict[str, list[float]] = field(default_factory=dict)
    log: list[dict] = field(default_factory=list)  # summary.json's "stalls": each restart, and the failure

    def check(self, silences: dict[str, tuple[float, str]], now: float | None = None) -> list[str]:
        """silences: component -> (seconds without progress, what it is stuck
        in). The progress line's names of the stalled ones, the longest silent first; raises
        StalledError for one past its limit that has not recovered from its restart."""
        now = time.monotonic() if now is None else now
        limit = STALL_LIMIT * self.stall_s
        named: list[tuple[float, str]] = []
        for name, (seconds, what) in silences.items():
            since = self.restarted.get(name)
            if since is not None:
                since[1] = max(since[1], seconds)
                if now - since[0] >= limit and since[1] < self.stall_s:
                    del self.restarted[name]  # never stalled over a whole limit since its restart: recovered
            if seconds < self.stall_s:
                continue
            named.append((seconds, f"{name} {seconds:.0f}s"))
            if seconds < limit:
                continue
            if name in self.restarted:
                self.log.append({"component": name, "silent_s": round(seconds, 1), "what": what, "action": "failed"})
                raise StalledError(
                    f"{name} {what} for {seconds:.0f} s, again after a restart (run.stall_s = {self.stall_s:g}): "
                    "a hung process or env"
                )
            self.restarted[name] = [now, 0.0]
            self.log.append({"component": name, "silent_s": round(seconds, 1), "what": what, "action": "restarted"})
            self.restart(name)
        return [text for _, text in sorted(named, key=lambda n: -n[0])]


class StalledError(JobError):
    """A component that stayed silent past its limit after a restart."""
