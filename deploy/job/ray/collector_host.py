"""Several collectors in one Ray actor process (actors.collectors_per_process):
`CollectorHost`, the actor, each collector's loop a thread of it; and
`HostedCollector`, the driver's handle on one of them, with the methods of a
collector actor's handle. More: docs/modules.md."""

from __future__ import annotations

from typing import Any

from actors.collector import Collector
from deploy.job.ray.eval_host import EvaluatingCollector
from deploy.job.ray.placement import Demand


class CollectorHost:
    """Collectors `first` .. `first + len(collectors) - 1` of a job in one
    process; the host of collector 0 gives it the evaluator. Each method
    names the collector by its slot here (its index minus `first`); weights
    go to every collector of the host at once unless a slot is named."""

    def __init__(self, collectors: list[dict[str, Any]], evaluation: dict | None = None):
        self._collectors: list[Collector] = [
            EvaluatingCollector(**kwargs, evaluation=evaluation)
            if slot == 0 and evaluation is not None
            else Collector(**kwargs)
            for slot, kwargs in enumerate(collectors)
        ]

    def _of(self, slot: int | None) -> list[Collector]:
        return self._collectors if slot is None else [self._collectors[slot]]

    def run(self, sink, progress: dict | None, slot: int) -> dict:
        return self._collectors[slot].run(sink, progress)

    def set_weights(self, payload: bytes, slot: int | None = None) -> None:
        for collector in self._of(slot):
            collector.set_weights(payload)

    def rewind_weights(self, slot: int | None = None) -> None:
        for collector in self._of(slot):
            collector.rewind_weights()

    def stats(self, slot: int) -> dict:
        return self._collectors[slot].stats()

    def progress(self, slot: int) -> dict:
        return self._collectors[slot].progress()

    def stop(self, slot: int) -> None:
        self._collectors[slot].stop()

    def eval_results(self) -> list[dict]:
        first = self._collectors[0]
        assert isinstance(first, EvaluatingCollector), "asked of collector 0's host only"
        return first.eval_results()


class _SlotCall:
    """`host.method` with the slot passed last: `.remote(*args)` as a collector actor's method takes it."""

    def __init__(self, method: Any, slot: int):
        self._method, self._slot = method, slot

    def remote(self, *args: Any) -> Any:
        return self._method.remote(*args, self._slot)


class HostedCollector:
    """Collector `slot` of the CollectorHost actor `host`, as the driver uses a
    collector actor's handle (run, set_weights, rewind_weights, stats,
    progress, stop, eval_results, where); `host` is the handle Ray kills and
    restarts, with every collector in it."""

    def __init__(self, host: Any, slot: int):
        self.host, self.slot = host, slot
        self.run = _SlotCall(host.run, slot)
        self.set_weights = _SlotCall(host.set_weights, slot)
        self.rewind_weights = _SlotCall(host.rewind_weights, slot)
        self.stats = _SlotCall(host.stats, slot)
        self.progress = _SlotCall(host.progress, slot)
        self.stop = _SlotCall(host.stop, slot)
        self.eval_results, self.where = host.eval_results, host.where  # the host's own (collector 0's; its node)


def process_of(collector: Any) -> Any:
    """The actor handle whose process runs `collector` (the handle itself unless hosted)."""
    return collector.host if isinstance(collector, HostedCollector) else collector


def host_groups(num_collectors: int, per_process: int) -> list[range]:
    """The collectors of each host, in order: [0, K), [K, 2K), ... (the last may hold fewer)."""
    return [range(first, min(first + per_process, num_collectors)) for first in range(0, num_collectors, per_process)]


def host_demand(demands: list[Demand]) -> Demand:
    """One process's demand: its collectors' resources summed, where the first is planned. The others are
    re-pinned there, so the plan's home shards (by each collector's node) say where their data goes."""
    first = demands[0]
    resources: dict = {}
    for d in demands:
        d.node_id, d.soft = first.node_id, first.soft
        for k, v in d.resources.items():
            resources[k] = resources.get(k, 0) + v
    return Demand(
        first.role,
        sum(d.num_cpus for d in demands),
        sum(d.num_gpus for d in demands),
        resources,
        first.strategy,
        first.node_id,
        first.soft,
    )
