"""One collector as the driver sees it: the stats it continues from, the
process they are accepted from, its restarts, and when they have become a
crash loop. Plain Python (no Ray): Topology feeds it what Ray says."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from deploy.job.errors import JobError

# Restarts of one collector in a row, each after less than a chunk of env steps: a crash loop.
MAX_FUTILE_RESTARTS = 5
# Without Ray's restart count: failed calls this close together, with no new
# process reporting in between, are one death.
DEATH_BURST_S = 5.0


def starting_stats(index: int, progress: dict) -> dict:
    """Until a collector's loop has restored its counters, the ones it continues from."""
    return {
        "index": index,
        "env_steps": progress["env_steps"],
        "episodes": progress["episodes"],
        "policy_version": -1,
        "weight_updates": 0,
        "epsilon": None,
        "mean_return": None,
        "pid": None,
        "env_failures": 0,
        "refused_weights": 0,
    }


@dataclass
class CollectorRecord:
    index: int
    stats: dict  # the newest stats accepted; a restarted process continues from their counters
    restarts: int = 0
    # The process stats are accepted from: after a restart, the new one's only
    # once it has been given its old counters (None until then).
    pid: int | None = None
    futile_restarts: int = 0
    steps_at_restart: int = 0
    ray_restarts: int = 0  # Ray's restart count at the last death counted
    last_death: float = field(default=-math.inf)  # monotonic time of the last failed call

    @classmethod
    def starting(cls, index: int, progress: dict) -> CollectorRecord:
        return cls(index, starting_stats(index, progress), steps_at_restart=progress["env_steps"])

    def accept(self, new: dict | None) -> dict:
        """The stats to go on with, given a poll's answer (None: no answer, a
        process restarting): the dead process's must not be taken as its
        successor's, nor a new process's before it has its old counters."""
        if new is None:
            return self.stats
        if self.pid is None or new["pid"] == self.pid:
            if self.pid is None and new["env_steps"] < self.stats["env_steps"]:
                return self.stats  # a new process not yet given its old counters
            self.pid = new["pid"]
            self.stats = new
        return self.stats  # else a restarted process check_loops has not handled yet

    def died(self, ray_restarts: int | None, chunk_size: int, now: float, last_error: str) -> None:
        """Its loop's call failed: count the death (once: calls go on failing
        on a process Ray has not yet seen die, and a lost node is declared
        dead seconds to a minute after its calls fail), and raise JobError
        for a crash loop: MAX_FUTILE_RESTARTS in a row, each after less than
        a chunk of env steps (the process gave the replay nothing)."""
        if self.pid is not None or self.restarts == 0:
            self.restarts += 1  # one restart until a new process reports
        if not self._same_death(ray_restarts, now):
            # Not "no step at all": steps are the last ones polled, so whether a
            # process that steps a little and dies is seen stepping is chance.
            futile = self.stats["env_steps"] - self.steps_at_restart < chunk_size
            self.futile_restarts = self.futile_restarts + 1 if futile else 0
        self.steps_at_restart = self.stats["env_steps"]
        self.pid = None
        if self.futile_restarts >= MAX_FUTILE_RESTARTS:
            raise JobError(
                f"the collector {self.index} keeps dying: {self.futile_restarts} restarts in a row, "
                f"each after less than a chunk ({chunk_size} env steps) (last: {last_error[:200]})"
            )

    def _same_death(self, ray_restarts: int | None, now: float) -> bool:
        """While Ray's restart count has not moved, it is the same death; a
        crash loop moves it at every death, however fast, and no process of
        it may ever answer a poll. Without the count: DEATH_BURST_S."""
        if ray_restarts is not None:
            self.restarts = max(self.restarts, ray_restarts)
            same, self.ray_restarts = ray_restarts == self.ray_restarts, ray_restarts
            return same
        same = self.pid is None and now - self.last_death < DEATH_BURST_S
        self.last_death = now
        return same
