"""Where each actor of a job runs: decided from the [placement] config section
and the nodes Ray reports, checked before any actor is created
(docs/placement.md: the two layouts, resources and strategies)."""

from __future__ import annotations

from dataclasses import dataclass, field

from common.config import Config, PlacementConfig
from deploy.job.errors import ResourceError

# Resources a node reports that are not a demand anyone makes by name.
_IMPLICIT = ("memory", "object_store_memory")
_EPS = 1e-9


class PlacementError(ResourceError):
    """A placement the cluster cannot satisfy; the message is the one line the user sees."""


@dataclass(frozen=True)
class Node:
    node_id: str
    ip: str
    resources: dict  # totals: CPU, GPU, custom


@dataclass
class Demand:
    """What one actor asks Ray for, and where it is pinned (node_id) if anywhere."""

    role: str
    num_cpus: float
    num_gpus: float = 0.0
    resources: dict = field(default_factory=dict)
    strategy: str = "DEFAULT"  # as configured; only SPREAD reaches Ray when not pinned
    node_id: str | None = None
    soft: bool = False  # pinned, but Ray may place it elsewhere when that node is gone or full

    def needs(self) -> dict:
        need = {"CPU": self.num_cpus, "GPU": self.num_gpus, **self.resources}
        return {k: float(v) for k, v in need.items() if v > 0}

    def ray_options(self) -> dict:
        options: dict = {"num_cpus": self.num_cpus, "num_gpus": self.num_gpus}
        if self.resources:
            options["resources"] = dict(self.resources)
        if self.node_id is not None:
            from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

            options["scheduling_strategy"] = NodeAffinitySchedulingStrategy(self.node_id, soft=self.soft)
        elif self.strategy == "SPREAD":
            options["scheduling_strategy"] = "SPREAD"
        return options


@dataclass
class Plan:
    mode: str  # "pack" or "spread"
    reason: str  # why this mode: the config, or what Ray reported
    collectors: list[Demand]
    shards: list[Demand]
    learner: Demand | None  # None: the learner runs in the driver
    nodes: list[Node]

    def home_shards(self, collector: int) -> list[int] | None:
        """The shards collector `collector` inserts into: those planned on its
        node (PER_NODE beside SPREAD collectors, the Ape-X layout), and any
        shard on a node with no collector planned (else it would stay empty,
        and the learner's probes of it be wasted); None, every shard, when it
        has none on its node or is not pinned."""
        node = self.collectors[collector].node_id
        if node is None:
            return None
        collector_nodes = {c.node_id for c in self.collectors}
        home = [j for j, d in enumerate(self.shards) if d.node_id == node]
        orphans = [j for j, d in enumerate(self.shards) if d.node_id not in collector_nodes]
        return sorted(home + orphans) if home else None

    def describe(self) -> dict:
        """summary.json's `placement`: the mode, why, and the nodes it was decided from."""
        return {
            "mode": self.mode,
            "reason": self.reason,
            "nodes": [{"node_id": n.node_id, "node_ip": n.ip, "resources": _public(n.resources)} for n in self.nodes],
        }


def _public(resources: dict) -> dict:
    return {k: v for k, v in resources.items() if k not in _IMPLICIT and not k.startswith("node:")}


def cluster_nodes() -> list[Node]:
    """The alive nodes Ray reports, sorted by IP then id (a stable order for PER_NODE)."""
    import ray

    nodes = [
        Node(n["NodeID"], n["NodeManagerAddress"], dict(n.get("Resources", {}))) for n in ray.nodes() if n.get("Alive")
    ]
    return sorted(nodes, key=lambda n: (n.ip, n.node_id))


def plan_placement(config: Config, nodes: list[Node], learner_in_driver: bool, driver_node: str | None = None) -> Plan:
    """Each collector's, shard's and (as an actor) the learner's Ray options.
    Raises PlacementError when the cluster cannot hold them (unless
    placement.autoscaling)."""
    p = config.placement
    a, r, l = config.actors, config.replay, config.learner
    with_cpus = [n for n in nodes if n.resources.get("CPU", 0) > 0]
    if p.mode == "auto":
        mode = "spread" if len(with_cpus) > 1 else "pack"
        reason = f"auto: Ray reports {len(with_cpus)} node{'s' if len(with_cpus) != 1 else ''} with CPUs"
    else:
        mode, reason = p.mode, f"placement.mode = {p.mode!r}"
    learner_gpus = max(l.num_gpus, 1.0 if l.device == "cuda" else 0.0)

    pack = mode == "pack"
    # Packed, collectors and shards share pack_cpus and every strategy is Ray's default.
    share = p.pack_cpus / (a.num_collectors + r.num_shards)

    def each(role: str, count: int) -> list[Demand]:  # the [placement] keys of a role: ROLE_num_cpus, ...
        cpus, gpus = getattr(p, f"{role}_num_cpus"), getattr(p, f"{role}_num_gpus")
        resources, strategy = getattr(p, f"{role}_resources"), getattr(p, f"{role}_strategy")
        return [
            Demand(role, share if pack else cpus, gpus, dict(resources), "DEFAULT" if pack else strategy)
            for _ in range(count)
        ]

    collectors, shards = each("collector", a.num_collectors), each("shard", r.num_shards)
    learner = (
        None
        if learner_in_driver
        else Demand(
            "learner",
            p.learner_num_cpus,
            learner_gpus,
            dict(p.learner_resources),
            "DEFAULT" if pack else p.learner_strategy,
        )
    )
    _add(collectors[0], p.evaluator_num_cpus, p.evaluator_num_gpus, p.evaluator_resources)  # collector 0 evaluates
    placed = [*collectors, *shards, *([learner] if learner else [])]
    if not nodes:
        raise PlacementError("placement: Ray reports no alive node")
    _check_each_fits_somewhere(placed, nodes, p.autoscaling, config)
    if pack:
        if len(nodes) > 1:  # one node for all of them, the driver's if it can hold them
            _pin_together(placed, nodes, driver_node, "placement.mode = 'pack'", p.autoscaling)
    else:
        _pin_spread(p, collectors, shards, learner, nodes)
    if not p.autoscaling:
        _check_capacity(placed, nodes)
    return Plan(mode, reason, collectors, shards, learner, nodes)


def _pin_spread(
    p: PlacementConfig, collectors: list[Demand], shards: list[Demand], learner: Demand | None, nodes: list[Node]
) -> None:
    """Spread: each role pinned as its strategy says (PACK: together; PER_NODE: one per node, SPREAD
    collectors beside them); a PACK or PER_NODE demand left unpinned (autoscaling: no node fits yet)
    gets Ray's default from ray_options(): Ray waits for a node."""
    for role, group in (("collector", collectors), ("shard", shards), ("learner", [learner] if learner else [])):
        strategy = group[0].strategy if group else "DEFAULT"
        if strategy == "PACK":
            _pin_together(group, nodes, None, f"placement.{role}_strategy = 'PACK'", p.autoscaling)
        elif strategy == "PER_NODE":
            _pin_per_node(group, collectors[-1] if collectors else None, nodes, p.autoscaling)
            if p.collector_strategy == "SPREAD":
                _next_to(collectors, group)


def _add(d: Demand, num_cpus: float, num_gpus: float, resources: dict) -> None:
    d.num_cpus += num_cpus
    d.num_gpus += num_gpus
    for k, v in resources.items():
        d.resources[k] = d.resources.get(k, 0) + v


def _fits(need: dict, free: dict) -> bool:
    return all(free.get(k, 0.0) + _EPS >= v for k, v in need.items())


def _shown(need: dict) -> str:
    return ", ".join(f"{k} {v:g}" for k, v in need.items()) or "nothing"


def _check_each_fits_somewhere(placed: list[Demand], nodes: list[Node], autoscaling: bool, config: Config) -> None:
    """One line for a demand that no node could ever meet."""
    if autoscaling:
        return
    have = sorted({k for n in nodes for k in _public(n.resources)})
    for d in placed:
        for k in d.needs():
            if not any(n.resources.get(k, 0) > 0 for n in nodes):
                if k == "GPU" and d.role == "learner":
                    why = f"learner.device = {config.learner.device!r}, learner.num_gpus = {config.learner.num_gpus:g}"
                    raise PlacementError(
                        f"{why}: the learner needs a GPU but no node of this Ray cluster has one "
                        "(set placement.autoscaling = true if its autoscaler adds GPU nodes)"
                    )
                key = "num_gpus" if k == "GPU" else "num_cpus" if k == "CPU" else "resources"
                raise PlacementError(
                    f"placement.{d.role}_{key}: no node of this Ray cluster has {k!r} (its nodes have: "
                    f"{', '.join(have)}); set placement.autoscaling = true if its autoscaler adds such nodes"
                )
        if not any(_fits(d.needs(), n.resources) for n in nodes):
            raise PlacementError(
                f"placement: a {d.role} asks for {_shown(d.needs())}, more than any one node of this Ray cluster has "
                f"({'; '.join(f'{n.ip}: {_shown(_public(n.resources))}' for n in nodes)})"
            )


def _pin_together(group: list[Demand], nodes: list[Node], prefer: str | None, why: str, autoscaling: bool) -> None:
    """Every demand of `group` on the one node (the preferred one first) that holds them all."""
    total: dict = {}
    for d in group:
        for k, v in d.needs().items():
            total[k] = total.get(k, 0.0) + v
    ordered = sorted(nodes, key=lambda n: (n.node_id != prefer, -n.resources.get("CPU", 0.0)))
    for n in ordered:
        if _fits(total, n.resources):
            for d in group:
                d.node_id = n.node_id
            return
    if not autoscaling:
        raise PlacementError(f"{why}: no one node holds {len(group)} actors needing {_shown(total)} together")


def _pin_per_node(shards: list[Demand], collector: Demand | None, nodes: list[Node], autoscaling: bool) -> None:
    """Shard j on the j-th node (round-robin) that can hold a collector and a shard."""
    both = dict(shards[0].needs()) if shards else {}
    for k, v in (collector.needs() if collector else {}).items():
        both[k] = both.get(k, 0.0) + v
    hosts = [n for n in nodes if _fits(both, n.resources)] or [
        n for n in nodes if _fits(shards[0].needs(), n.resources)
    ]
    if not hosts:
        if autoscaling:
            return
        raise PlacementError("placement.shard_strategy = 'PER_NODE': no node can hold a shard")
    for j, d in enumerate(shards):
        # Soft: where its node is lost, Ray restarts it on another (it reloads its snapshot from run storage).
        d.node_id, d.soft = hosts[j % len(hosts)].node_id, True


def _next_to(collectors: list[Demand], shards: list[Demand]) -> None:
    """Collector i on the node of shard i (round-robin over the shards' nodes):
    every collector has a shard on its node. Soft: a collector whose node is
    gone restarts elsewhere."""
    hosts = list(dict.fromkeys(d.node_id for d in shards if d.node_id is not None))
    for i, d in enumerate(collectors):
        if hosts:
            d.node_id, d.soft = hosts[i % len(hosts)], True


def _check_capacity(placed: list[Demand], nodes: list[Node]) -> None:
    """A first fit of every demand into the nodes' totals: if it fails, some
    actor would wait for ever. Pinned actors first, then the rest, each on
    the node with the most CPUs left that holds it."""
    free = {n.node_id: dict(n.resources) for n in nodes}
    ips = {n.node_id: n.ip for n in nodes}
    counts: dict = {}
    for d in sorted(placed, key=lambda d: (d.node_id is None, d.soft)):  # hard pins, soft pins, the rest
        counts[d.role] = counts.get(d.role, 0) + 1
        need = d.needs()
        anywhere = sorted(free, key=lambda i: -free[i].get("CPU", 0.0))
        if d.node_id is None:
            choices = anywhere
        else:
            choices = [d.node_id, *anywhere] if d.soft else [d.node_id]
        target = next((i for i in choices if _fits(need, free[i])), None)
        if target is None:
            roles: dict[str, list[Demand]] = {}
            for e in placed:
                roles.setdefault(e.role, []).append(e)
            asked = "; ".join(
                f"{len(g)} {role}{'s' if len(g) > 1 else ''} x {_shown(g[0].needs())}" for role, g in roles.items()
            )
            left = "; ".join(f"{ips[i]}: {_shown(_public(f))}" for i, f in free.items())
            where = f" on its node {ips[d.node_id]}" if d.node_id and not d.soft else ""
            raise PlacementError(
                f"placement: the cluster cannot hold the job ({asked}): {d.role} {counts[d.role] - 1} does not fit{where} "
                f"(left: {left}); lower placement.*_num_cpus, use placement.mode = 'pack', or set placement.autoscaling = true"
            )
        for k, v in need.items():
            free[target][k] = free[target].get(k, 0.0) - v
