"""`BootstrapAhead`: the next batch's bootstrap computed in a second thread while this batch's update runs. More: docs/modules.md."""

from __future__ import annotations

import copy
from concurrent.futures import Future, ThreadPoolExecutor

import torch
from torch import Tensor

from common.nets.torch_module import QNetwork

Bootstrap = tuple[Tensor, Tensor | None]  # the target head's values on next_obs, the online Q there (double DQN)


@torch.no_grad()
def bootstrap(target: QNetwork, online: QNetwork, next_obs: Tensor, double_dqn: bool) -> Bootstrap:
    """The target head's values on next_obs, and the online net's Q there (double DQN's action choice)."""
    return target.head_outputs(next_obs), online(next_obs) if double_dqn else None


class BootstrapAhead:
    """learner.parallel_bootstrap: a conv net's update is a third bootstrap
    (the target's and the online net's passes over next_obs, no graph) and
    two thirds the pass over obs with its backward and Adam. The bootstrap
    needs nothing of this update, so it is computed one batch ahead, in a
    thread of its own (torch releases the GIL inside its ops), on the idle
    part of the second core, while the learner's thread updates on the batch
    before. Its online network is a copy (`lagged`) refreshed from the live
    one between updates, never read while Adam writes: double DQN's action
    choice for a batch is made with parameters one update older than the
    learner's (those before the update of the batch before), where the
    target's are up to target_period updates old anyway."""

    def __init__(self, online: QNetwork, target: QNetwork, double_dqn: bool):
        self.online, self.target, self.double_dqn = online, target, double_dqn
        self.lagged = copy.deepcopy(online).requires_grad_(False)
        self._thread = ThreadPoolExecutor(1, thread_name_prefix="qfleet-bootstrap")
        self._pending: Future[Bootstrap] | None = None
        self._next_obs: Tensor | None = None

    @property
    def running(self) -> bool:
        """Whether a bootstrap was started and not yet taken."""
        return self._pending is not None

    def start(self, next_obs: Tensor) -> None:
        """Begin the bootstrap of the batch after the one about to be updated
        on (the one before's must have been taken with `result()`)."""
        assert self._pending is None, "BootstrapAhead.start: the previous bootstrap was not taken"
        with torch.no_grad():
            for lagged, live in zip(self.lagged.parameters(), self.online.parameters()):
                lagged.copy_(live)
        self._next_obs = next_obs
        self._pending = self._thread.submit(bootstrap, self.target, self.lagged, next_obs, self.double_dqn)

    def result(self) -> Bootstrap:
        """The bootstrap begun by the last `start()` (waits for it)."""
        assert self._pending is not None, "BootstrapAhead.result: nothing was started"
        pending, self._pending = self._pending, None
        return pending.result()

    def settle(self) -> None:
        """Wait until the thread is done with the networks (before the target
        or a checkpoint replaces them in place); the result stays to be taken."""
        if self._pending is not None:
            self._pending.exception()

    def restart(self) -> None:
        """The target was replaced (after `settle()`): the bootstrap begun is
        made again with it, as the serial update of its batch would see it."""
        if self._pending is not None:
            assert self._next_obs is not None
            self._pending = self._thread.submit(bootstrap, self.target, self.lagged, self._next_obs, self.double_dqn)

    def drop(self) -> None:
        """Forget a started bootstrap (its networks are being replaced by a checkpoint's)."""
        self.settle()
        self._pending = self._next_obs = None
