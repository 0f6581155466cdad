"""Where each actor of a job did run: asked of the actor itself (`where()`),
read without waiting (`Locations`), and what summary.json says of it. The
plan of where they should run is placement.py's."""

from __future__ import annotations

import os


class Whereabouts:
    """Mixed into an actor class: `where()` answers from inside its process."""

    def where(self) -> dict:
        import psutil

        try:
            info = psutil.Process().memory_full_info()
            rss, pss = info.rss / 2**20, getattr(info, "pss", info.rss) / 2**20
        except psutil.Error:
            rss = pss = 0.0
        return {**driver_whereabouts(), "rss_mb": rss, "pss_mb": pss}


def located(cls: type) -> type:
    """`cls` with `where()`. The name stays the same: Ray titles an actor's
    process ray::<class name>, and people and tests find processes by it."""
    return type(cls.__name__, (Whereabouts, cls), {"__doc__": cls.__doc__, "__qualname__": cls.__qualname__})


def driver_whereabouts() -> dict:
    """The driver's own node (the learner's, when it runs in the driver)."""
    import ray

    return {
        "node_id": ray.get_runtime_context().get_node_id(),
        "node_ip": ray.util.get_node_ip_address(),
        "pid": os.getpid(),
    }


class Locations:
    """The latest `where()` answer of each actor, asked without waiting:
    a call goes out (at the start, after a restart, every `period_s` when
    the actors' memory is counted) and its answer is read when it is there."""

    def __init__(self, period_s: float | None = None):
        self.period_s = period_s  # None: ask once per process (where it runs does not change)
        self.known: dict = {}  # key -> the latest answer
        self.moves: list[dict] = []  # an actor seen on another node than before (its node lost, it restarted elsewhere)
        self._handles: dict = {}
        self._calls: dict = {}  # key -> ref in flight
        self._asked_at = 0.0

    def ask(self, handles: dict) -> None:
        """handles: key (e.g. ("collector", 0)) -> an actor with where()."""
        import time

        self._handles.update(handles)
        for key, handle in handles.items():
            if key not in self._calls:
                self._calls[key] = handle.where.remote()
        self._asked_at = time.monotonic()

    def again(self, key, handle=None) -> None:
        """Ask a restarted actor anew (the call in flight went to the process that
        died); `handle`: the actor that replaced it, when it is a new one."""
        self._calls.pop(key, None)
        if handle is not None:
            self._handles[key] = handle
        if key in self._handles:
            self.ask({key: self._handles[key]})

    def collect(self, timeout_s: float = 0.0) -> None:
        import time

        import ray
        from ray.exceptions import RayError

        if self._calls:
            refs = list(self._calls.values())
            answered, _ = ray.wait(refs, num_returns=len(refs), timeout=timeout_s)
            ready = set(answered)
            for key, ref in list(self._calls.items()):
                if ref in ready:
                    del self._calls[key]
                    try:
                        answer = ray.get(ref)
                    except RayError:  # died before it answered: its restart is asked again
                        continue
                    before = self.known.get(key)
                    if before and before.get("node_id") and answer.get("node_id") != before.get("node_id"):
                        self.moves.append(
                            {
                                "actor": f"{key[0]} {key[1]}",
                                "from": before.get("node_ip"),
                                "to": answer.get("node_ip"),
                                "from_node_id": before.get("node_id"),
                                "to_node_id": answer.get("node_id"),
                            }
                        )
                    self.known[key] = answer
        if self.period_s is not None and time.monotonic() - self._asked_at >= self.period_s:
            self.ask(self._handles)

    def of(self, key) -> dict:
        """node_id and node_ip where the actor was last seen (None: not yet known)."""
        seen = self.known.get(key, {})
        return {"node_id": seen.get("node_id"), "node_ip": seen.get("node_ip")}

    def memory_mb(self) -> tuple[float, float]:
        """(RSS, PSS) summed over the actors' latest answers."""
        return (
            sum(w.get("rss_mb", 0.0) for w in self.known.values()),
            sum(w.get("pss_mb", 0.0) for w in self.known.values()),
        )
