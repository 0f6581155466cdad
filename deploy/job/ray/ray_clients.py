"""What collectors and the learner are handed in a Ray job. More: docs/modules.md."""

from __future__ import annotations

from typing import Any

import ray
from ray.exceptions import ObjectLostError, RayActorError

from common import wire
from common.batch import FrameChunk, TransitionBatch
from replay.client import ShardDown
from replay.wire_shard import decode_sample, encode_priorities


class RayTransport:
    """Calls to WireShard actors; an answer from a dead shard raises ShardDown."""

    immediate = False

    def __init__(self, shards: list):
        self.shards = shards
        self.num_shards = len(shards)

    def prepare(self, batch: TransitionBatch | FrameChunk) -> bytes:
        return wire.encode_chunk(batch) if isinstance(batch, FrameChunk) else wire.encode_batch(batch)

    def insert(self, shard: int, prepared: bytes, n: int):
        return self.shards[shard].insert.remote(prepared, n)

    def sample(self, shard: int, n: int):
        return self.shards[shard].sample.remote(n)

    def update_priorities(self, shard: int, keys, priorities):
        return self.shards[shard].update_priorities.remote(encode_priorities(keys, priorities))

    def wait(self, calls: list, timeout_s: float) -> list:
        if not calls:
            return []
        ready, rest = ray.wait(calls, num_returns=1, timeout=timeout_s)
        if ready and rest:
            ready += ray.wait(rest, num_returns=len(rest), timeout=0)[0]
        return ready

    def result(self, call) -> Any:
        try:
            answer = ray.get(call)
        except (RayActorError, ObjectLostError) as e:
            # ObjectLostError: the answer was stored on a node that is gone
            # (ObjectReconstructionFailedError: the shard's node lost, and
            # with it the sample it had just written): that shard is down too.
            raise ShardDown(str(e).splitlines()[0]) from None
        # A sample answer is a "sample" document; insert and priorities answer an int.
        return decode_sample(answer) if isinstance(answer, bytes) else answer


class RayWeightsPublisher:
    """Consumers are named actors, looked up at the first publish: the learner
    can then be created before them, and its slow start (torch) overlaps theirs.

    Each consumer has at most one set_weights call in flight; one still busy
    (or restarting) is skipped and gets a later version, so the learner never
    waits on a consumer. The newest version's ref is kept (`latest()`): a
    collector that restarts while the learner has nothing new to publish is
    handed it, instead of waiting for a version that may never come."""

    def __init__(self, consumer_names: list[str], namespace: str | None = None):
        self.consumer_names = consumer_names
        self.namespace = namespace  # None: the job's own
        self._consumers: list | None = None
        self._pending: list = []
        self._latest: ray.ObjectRef | None = None
        self.latest_version = -1

    def publish(self, version: int, weights: dict) -> None:
        if self._consumers is None:
            self._consumers = [ray.get_actor(name, namespace=self.namespace) for name in self.consumer_names]
            self._pending = [None] * len(self._consumers)
        ref = ray.put(wire.encode_weights(version, weights))  # one put per version
        self._latest, self.latest_version = ref, version
        for i, consumer in enumerate(self._consumers):
            if self._pending[i] is not None and not ray.wait([self._pending[i]], timeout=0)[0]:
                continue
            # A top-level ref argument arrives as the bytes it names.
            self._pending[i] = consumer.set_weights.remote(ref)

    def latest(self) -> list:
        """[the newest weights' ref] (in a list, so Ray passes the ref itself), or []."""
        return [self._latest] if self._latest is not None else []


def actor_restarts(actor) -> int | None:
    """How many times Ray has restarted `actor` (the GCS actor table's count);
    None where it cannot be read. Ray's public state API needs the dashboard
    (ray[default]); this reads the table the way `ray._private.state` does,
    so a later Ray that moves it gives None and the caller falls back."""
    try:
        from ray._private import state

        return int(state.actors(actor._actor_id.hex())["NumRestarts"])
    except Exception:  # noqa: BLE001 (any failure reads as "unknown")
        return None
