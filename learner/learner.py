"""`Learner`: online and target Q-networks, Adam, and the update loop. More: docs/modules.md."""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np
import torch
from torch import Tensor

from common import wire
from common.batch import SampledBatch
from common.config import LearnerConfig
from common.interfaces import BatchSource, WeightsPublisher
from common.metrics import Timers
from common.nets import NetSpec, WeightsError, check_weights
from common.nets.torch_module import QNetwork, load_weights, weights_of
from common.schedules import linear_decay
from learner import backprop
from learner.adam import FusedAdam
from learner.bootstrap_ahead import BootstrapAhead, bootstrap
from learner.variants import variant_for
from learner.variants.td import ItemColumns, td_loss

CHECKPOINT_KIND = "learner_checkpoint"
# With no batch for this long (the rate limiter holds the learner: no new
# data), the current weights are published again, so a collector that
# restarted meanwhile gets them; the metric replay/starved_publishes counts it.
STARVED_PUBLISH_S = 2.0


class DivergenceError(RuntimeError):
    """The loss is no longer finite: training has diverged."""


def _checked_rng_state(rng: np.ndarray) -> torch.Tensor:
    """torch's CPU generator state from a checkpoint, tried on a scratch
    generator first (torch rejects a malformed one only when it is set)."""
    expected = tuple(torch.get_rng_state().shape)
    if rng.dtype != np.uint8 or rng.shape != expected:
        raise wire.WireError(f"{CHECKPOINT_KIND}.torch_rng: expected {expected[0]} uint8 bytes")
    state = torch.from_numpy(rng.copy())
    try:
        torch.Generator().set_state(state)
    except (RuntimeError, ValueError) as e:
        raise wire.WireError(f"{CHECKPOINT_KIND}.torch_rng: not a torch generator state ({e})") from None
    return state


class NoCudaError(RuntimeError):
    """learner.device = 'cuda' where torch has no CUDA device."""


def resolve_device(device: str) -> str:
    """'auto' is cuda where this process sees a CUDA device, else cpu."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


class Learner:
    def __init__(
        self,
        config: LearnerConfig,
        spec: NetSpec,
        source: BatchSource,
        publisher: WeightsPublisher,
        seed: int,
        num_threads: int | None = None,
    ):
        torch.set_num_threads(num_threads or config.num_threads)
        if config.device == "cuda" and not torch.cuda.is_available():
            raise NoCudaError("learner.device = 'cuda' but torch sees no CUDA device here")
        self.config, self.spec = config, spec
        self.source, self.publisher = source, publisher
        self.device = torch.device(resolve_device(config.device))
        torch.manual_seed(seed)
        self.online = QNetwork(spec).to(self.device)
        self.target = QNetwork(spec).to(self.device)
        self.target.load_state_dict(self.online.state_dict())
        self.target.requires_grad_(False)
        # Noisy layers (spec.noisy) learn with noise (both networks stay in training mode): drawn afresh each update.
        # The loss its head calls for (learner/variants/): TD, quantile or categorical.
        self.variant = variant_for(spec, config)
        # An MLP's expected-value update is backpropagated by hand (learner/backprop.py); every other through autograd.
        self._by_hand = not spec.conv and spec.head == "expected" and not spec.noisy
        # learner.parallel_bootstrap: the next batch's passes over next_obs in a thread of their own, beside this
        # batch's update (learner/bootstrap_ahead.py); the batch after the one updated on is held meanwhile.
        self._ahead = (
            BootstrapAhead(self.online, self.target, config.double_dqn)
            if config.parallel_bootstrap and not self._by_hand
            else None
        )
        self._held: SampledBatch | None = None
        # Fused: one kernel for all parameters (on this CPU about 1.3x torch's default loop).
        self.optimizer = FusedAdam(self.online.parameters(), lr=config.lr)
        self.updates = 0
        self.timers = Timers()
        self._last_metrics: dict[str, float] = {}
        # Moving average of how many updates old the sampled data is.
        self.data_age: float | None = None
        self._waits = 0  # step() calls that found no batch ready
        self.starved_publishes = 0
        self._stop = threading.Event()
        # step() and state() may run on different threads of a Ray actor:
        # a checkpoint must not see a half-applied update.
        self._lock = threading.Lock()

    # -- one update --------------------------------------------------------

    def step(self) -> dict[str, float] | None:
        with self.timers.time("sample"):
            sampled = self.source.sample() if self._ahead is None else self._sample_ahead()
        if sampled is None:
            self._waits += 1
            return None
        with self.timers.time("update"), self._lock:
            metrics, td_error = self._update(sampled)
        with self.timers.time("priorities"):
            self.source.update_priorities(sampled, np.abs(td_error))
        if self.updates % self.config.publish_period == 0:
            with self.timers.time("publish"):
                self.publish()
        age = self.updates - float(sampled.batch.policy_version.mean())
        self.data_age = age if self.data_age is None else 0.95 * self.data_age + 0.05 * age
        self._last_metrics = metrics
        return metrics

    def _sample_ahead(self) -> SampledBatch | None:
        """With the bootstrap ahead: the held batch, once the one after it is
        in hand (held in its place, its bootstrap begun by this update)."""
        if self._held is None:
            self._held = self.source.sample()
            if self._held is None:
                return None
        following = self.source.sample()
        if following is None:
            return None
        sampled, self._held = self._held, following
        return sampled

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        """A host array on the learner's device. On a GPU through pinned memory,
        asynchronously; observations cross as stored (uint8 pixels: a quarter of
        float32's bytes) and the network converts them on the device."""
        t = torch.from_numpy(np.ascontiguousarray(array))
        if self.device.type == "cuda":
            t = t.pin_memory()
        return t.to(self.device, non_blocking=True)

    def _update(self, sampled: SampledBatch) -> tuple[dict[str, float], np.ndarray]:
        """One update: an MLP's by hand (learner/backprop.py, the fast path), a
        conv network's through autograd. Same loss, target and optimiser."""
        b = sampled.batch
        obs, next_obs = self._tensor(b.obs), self._tensor(b.next_obs)
        items = (
            self._tensor(b.action),
            self._tensor(b.reward),
            self._tensor(b.discount),
            self._tensor(sampled.weights),
        )
        if self.spec.noisy:
            self.online.reset_noise()  # torch's generator: seeded, and in the checkpoint
            self.target.reset_noise()
        if self._by_hand:
            metrics, td_error = self._backprop_update(obs, next_obs, items)
        else:
            metrics, td_error = self._autograd_update(obs, next_obs, items)
        self.updates += 1
        if self.config.lr_schedule == "linear":
            self.optimizer.lr = self.learning_rate()
        if self.updates % self.config.target_period == 0:
            self._update_target()
        return metrics, td_error.cpu().numpy()

    def _check_finite(self, metrics: dict[str, float]) -> None:
        if not math.isfinite(metrics["losses/td_loss"]):
            raise DivergenceError(
                f"TD loss became {metrics['losses/td_loss']} at update {self.updates}; lower learner.lr?"
            )

    @torch.no_grad()  # the gradients are backpropagated by hand (learner/backprop.py)
    def _backprop_update(self, obs: Tensor, next_obs: Tensor, items: ItemColumns) -> tuple[dict[str, float], Tensor]:
        rows = len(obs)
        # One online pass over obs and next_obs: the first rows are the TD
        # estimate (backward reads only those), the rest the double-DQN
        # bootstrap's action choice.
        q_all, tape = backprop.forward(self.online, torch.cat([obs, next_obs]) if self.config.double_dqn else obs)
        q = q_all[:rows]
        next_q_target, _ = backprop.forward(self.target, next_obs)
        _, td_error, metrics, grad_q = td_loss(
            q,
            q_all[rows:] if self.config.double_dqn else next_q_target,
            next_q_target,
            *items,
            double_dqn=self.config.double_dqn,
            huber_delta=self.config.huber_delta,
            bootstrap_epsilon=self.config.bootstrap_epsilon,
        )
        self._check_finite(metrics)
        backprop.backward(self.online, tape, grad_q, rows)  # sets every .grad
        metrics["losses/grad_norm"] = self._adam_step()  # clipped inside
        return metrics, td_error

    def _autograd_update(self, obs: Tensor, next_obs: Tensor, items: ItemColumns) -> tuple[dict[str, float], Tensor]:
        # A conv net's cost is arithmetic, not per-operation overhead: autograd
        # does it, and the bootstrap's passes run without a graph. The loss is
        # the variant's (learner/variants/): the head's values in, priorities out.
        if self._ahead is None:
            next_target, next_q_online = self._bootstrap(next_obs)
        else:
            if not self._ahead.running:  # the first update: its own bootstrap, at once
                self._ahead.start(next_obs)
            next_target, next_q_online = self._ahead.result()
            assert self._held is not None  # _sample_ahead() holds the batch after this one
            self._ahead.start(self._tensor(self._held.batch.next_obs))  # beside the rest of this update
        outputs = self.online.head_outputs(obs)
        loss, priorities, metrics = self.variant.loss(outputs, next_q_online, next_target, items)
        return self._step_on(loss, metrics), priorities

    def _bootstrap(self, next_obs: Tensor) -> tuple[Tensor, Tensor | None]:
        """The target head's values on next_obs, and the online net's Q there (double DQN's action choice)."""
        return bootstrap(self.target, self.online, next_obs, self.config.double_dqn)

    def _step_on(self, loss: Tensor, metrics: dict[str, float]) -> dict[str, float]:
        """Backpropagate `loss` through autograd, clip, take Adam's step."""
        self._check_finite(metrics)
        self.optimizer.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]  # torch's Tensor.backward is unannotated
        metrics["losses/grad_norm"] = self._adam_step()
        return metrics

    def _adam_step(self) -> float:
        """Adam's step on the gradients clipped to max_grad_norm; their norm before clipping."""
        norm = self.optimizer.step(max_grad_norm=self.config.max_grad_norm)
        assert norm is not None  # LearnerConfig requires a max_grad_norm
        return float(norm)

    def learning_rate(self) -> float:
        c = self.config
        if c.lr_schedule == "constant":
            return c.lr
        return linear_decay(self.updates, c.lr, c.lr_final, c.lr_decay_updates)

    @torch.no_grad()
    def _update_target(self) -> None:
        if self._ahead is not None:
            self._ahead.settle()  # the next batch's bootstrap reads the target: done with it before it changes
        tau = self.config.target_tau
        if tau >= 1.0:
            self.target.load_state_dict(self.online.state_dict())
        else:
            for t, o in zip(self.target.parameters(), self.online.parameters()):
                t.lerp_(o, tau)
        if self._ahead is not None:
            self._ahead.restart()  # with the new target (once every target_period updates)

    # -- weights -----------------------------------------------------------

    def weights(self) -> tuple[int, dict[str, np.ndarray]]:
        """(version, online-network arrays): all that inference needs."""
        return self.updates, weights_of(self.online)

    def publish(self) -> None:
        self.publisher.publish(*self.weights())

    # -- checkpoints -------------------------------------------------------

    def state(self) -> bytes:
        """Everything needed to continue: both networks, Adam's moments, the
        update count (the weights version) and torch's RNG, as one document."""
        with self._lock:
            body = {
                "updates": self.updates,
                "online": weights_of(self.online),
                "target": weights_of(self.target),
                "adam": self.optimizer.state(),
                "torch_rng": torch.get_rng_state().numpy(),
            }
        return wire.encode(CHECKPOINT_KIND, body)

    def load_state(self, payload: bytes) -> None:
        """Continue from `state()`; raises WireError (changing nothing) if it does not fit."""
        body = wire.decode(payload, CHECKPOINT_KIND)
        updates = wire.require(body, "updates", int, CHECKPOINT_KIND)
        online = wire.require(body, "online", dict, CHECKPOINT_KIND)
        target = wire.require(body, "target", dict, CHECKPOINT_KIND)
        adam = wire.require(body, "adam", list, CHECKPOINT_KIND)
        rng = wire.require(body, "torch_rng", np.ndarray, CHECKPOINT_KIND)
        # Everything is checked before anything is replaced: a refused
        # checkpoint leaves this learner exactly as it was.
        if updates < 0:
            raise wire.WireError(f"{CHECKPOINT_KIND}.updates: must be >= 0, got {updates}")
        for name, arrays in (("online", online), ("target", target)):
            try:
                check_weights(self.spec, arrays)  # names, shapes, dtype and finiteness fit this network
                for key, value in arrays.items():  # and magnitudes a trained network has (1e30 gives inf Q)
                    wire.check_weight_array(key, value)
            except (WeightsError, wire.WireError) as e:
                raise wire.WireError(f"{CHECKPOINT_KIND}.{name}: {e}") from None
        try:
            self.optimizer.check_state(adam)
        except ValueError as e:
            raise wire.WireError(f"{CHECKPOINT_KIND}.adam: {e}") from None
        rng_state = _checked_rng_state(rng)
        with self._lock:
            if self._ahead is not None:  # a bootstrap begun with the networks replaced here is of no use
                self._ahead.drop()
                self._held = None
            load_weights(self.online, online)
            load_weights(self.target, target)
            self.optimizer.load_state(adam)
            torch.set_rng_state(rng_state)
            self.updates = updates
            # The schedule's rate at this update, not its start, from the first update on.
            self.optimizer.lr = self.learning_rate()

    # -- the loop of a job -------------------------------------------------

    def run(self, max_updates: int | None = None) -> dict[str, Any]:
        """step() until stop() (or max_updates); waits briefly when no batch is
        ready, and never forever: starved for STARVED_PUBLISH_S, it publishes
        the current weights again (a restarted collector may be waiting)."""
        last_batch = time.monotonic()
        while not self._stop.is_set() and (max_updates is None or self.updates < max_updates):
            if self.step() is not None:
                last_batch = time.monotonic()
                continue
            if time.monotonic() - last_batch >= STARVED_PUBLISH_S:
                self.publish()
                self.starved_publishes += 1
                last_batch = time.monotonic()
            self._stop.wait(0.002)
        return self.stats()

    def stop(self) -> None:
        """Ends run() (also one not started yet: a stop() is never lost)."""
        self._stop.set()

    def stats(self) -> dict[str, Any]:
        return {
            "updates": self.updates,
            "replay/data_age": self.data_age,
            "replay/learner_waits": self._waits,
            "replay/starved_publishes": self.starved_publishes,
            "time": time.time(),
            **self._last_metrics,
            **self.timers.means_ms(),
        }
