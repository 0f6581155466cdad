"""The Q-network: each architecture defined once, as data every backend reads. More: docs/modules.md."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.errors import RefusedInput

# (out channels, kernel, stride) per conv layer; no padding.
ARCHITECTURES: dict[str, tuple[tuple[int, int, int], ...]] = {
    "mlp": (),
    "nature_cnn": ((32, 8, 4), (64, 4, 2), (64, 3, 1)),
    "small_cnn": ((16, 3, 1),),
}
# Images at least this wide and high get the Nature CNN; smaller ones (MinAtar's
# 10x10, a pixel grid world) the small CNN, whose 3x3 kernel fits them.
NATURE_MIN_SIDE = 36


class WeightsError(RefusedInput):
    """A weight map that does not fit the network's shape."""


def architecture(name: str, input_shape: tuple[int, ...]) -> tuple[tuple[int, int, int], ...]:
    """The conv layers of `name` ("auto": an MLP for vectors, a CNN by image size)."""
    if name == "auto":
        if len(input_shape) != 3:
            name = "mlp"
        else:
            name = "nature_cnn" if min(input_shape[1:]) >= NATURE_MIN_SIDE else "small_cnn"
    if name not in ARCHITECTURES:
        raise WeightsError(f"network {name!r}: expected one of {', '.join(ARCHITECTURES)} or 'auto'")
    return ARCHITECTURES[name]


@dataclass(frozen=True)
class NetSpec:
    input_shape: tuple[int, ...]
    num_actions: int
    hidden: tuple[int, ...]
    dueling: bool = False
    conv: tuple[tuple[int, int, int], ...] = ()
    input_scale: float = 1.0  # the input is multiplied by it first (1/255 for uint8 pixels)
    quantiles: int = 0  # QR-DQN: quantiles per action (0: one expected value per action)

    def __post_init__(self):
        if self.quantiles < 0:
            raise WeightsError(f"quantiles must be >= 0, got {self.quantiles}")
        object.__setattr__(self, "input_shape", tuple(int(d) for d in self.input_shape))
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        object.__setattr__(self, "conv", tuple(tuple(int(x) for x in layer) for layer in self.conv))
        if self.conv and len(self.input_shape) != 3:
            raise WeightsError(f"a conv network needs a (C, H, W) input, got {self.input_shape}")
        if self.conv and min(self.conv_output_shape()) < 1:
            raise WeightsError(f"input {self.input_shape} is too small for conv layers {self.conv}")

    @property
    def obs_dim(self) -> int:
        """The input's size, flattened (what an MLP's first layer takes)."""
        return math.prod(self.input_shape)

    def conv_output_shape(self) -> tuple[int, int, int]:
        c, h, w = self.input_shape
        for out, k, s in self.conv:
            c, h, w = out, (h - k) // s + 1, (w - k) // s + 1
        return c, h, w

    @property
    def feature_width(self) -> int:
        """What the trunk's first layer takes: the conv output flattened, or the flat input."""
        return math.prod(self.conv_output_shape()) if self.conv else self.obs_dim

    @property
    def outputs_per_action(self) -> int:
        """What the head gives each action: its quantiles, or one expected value."""
        return max(1, self.quantiles)

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """Every parameter's name and shape, in a fixed order."""
        shapes: dict[str, tuple[int, ...]] = {}
        if self.conv:
            channels = self.input_shape[0]
            for i, (out, k, _) in enumerate(self.conv):
                shapes[f"conv.{i}.weight"] = (out, channels, k, k)
                shapes[f"conv.{i}.bias"] = (out,)
                channels = out
        width = self.feature_width
        for i, h in enumerate(self.hidden):
            shapes[f"trunk.{i}.weight"] = (h, width)
            shapes[f"trunk.{i}.bias"] = (h,)
            width = h
        n, a = self.outputs_per_action, self.num_actions
        heads = {"value": n, "advantage": a * n} if self.dueling else {"head": a * n}
        for name, out in heads.items():
            shapes[f"{name}.weight"] = (out, width)
            shapes[f"{name}.bias"] = (out,)
        return shapes


def check_weights(spec: NetSpec, weights: Any) -> None:
    """WeightsError unless `weights` is a name -> float32 array map of exactly
    spec's parameters, with their shapes and finite values."""
    expected = spec.shapes()
    if not isinstance(weights, dict) or set(weights) != set(expected):
        got = sorted(map(str, weights)) if isinstance(weights, dict) else type(weights).__name__
        raise WeightsError(f"weights: expected parameters {sorted(expected)}, got {got}")
    for name, shape in expected.items():
        value = weights[name]
        if not isinstance(value, np.ndarray) or value.dtype != np.float32:
            raise WeightsError(f"weights.{name}: expected a float32 array, got {type(value).__name__}")
        if tuple(value.shape) != shape:
            raise WeightsError(f"weights.{name}: expected shape {shape}, got {tuple(value.shape)}")
        if not np.all(np.isfinite(value)):
            raise WeightsError(f"weights.{name}: contains NaN or inf")


# -- the dueling head: once, for numpy arrays and torch tensors ---------------

# A numpy array or a torch tensor: the functions below use only what both have
# (torch takes numpy's axis= / keepdims= too, though its type stubs do not say so).
Array = Any


def dueling_q(value: Array, advantage: Array) -> Array:
    """Q = V + A - mean_a A (Wang et al. 2016); value [B, 1] and advantage
    [B, A], or quantile by quantile: [B, 1, N] and [B, A, N]."""
    return value + advantage - advantage.mean(axis=1, keepdims=True)


def head_values(spec: NetSpec, head: Array = None, value: Array = None, advantage: Array = None) -> Array:
    """The head's outputs as [B, A] (or [B, A, N] for N quantiles), for numpy
    arrays and torch tensors alike: head [B, A*N], or dueling value [B, N]
    and advantage [B, A*N]."""
    n, a = spec.quantiles, spec.num_actions
    if spec.dueling:
        if n:
            return dueling_q(
                value.reshape(-1, 1, n), advantage.reshape(-1, a, n)
            )  # -1: an exported model's batch stays free
        return dueling_q(value, advantage)
    return head.reshape(-1, a, n) if n else head


def expected_q(spec: NetSpec, values: Array) -> Array:
    """Q per action from head_values: the quantiles' mean (QR-DQN), else as is."""
    return values.mean(axis=-1) if spec.quantiles else values


def dueling_grads(grad_q: Array) -> tuple[Array, Array]:
    """(dL/dV, dL/dA) from dL/dQ: dV = sum_a dQ_a, dA_k = dQ_k - mean_a dQ_a."""
    return grad_q.sum(axis=1, keepdims=True), grad_q - grad_q.mean(axis=1, keepdims=True)


# -- inference -----------------------------------------------------------------


class NumpyQNetwork:
    """Q(obs) of an MLP for a batch of observations, in NumPy, from a weight map."""

    def __init__(self, spec: NetSpec, weights: dict[str, np.ndarray]):
        if spec.conv:
            raise WeightsError("NumpyQNetwork runs MLPs only; conv networks infer through torch (make_inference)")
        check_weights(spec, weights)
        self.spec = spec
        # Transposed once here so each forward pass is x @ W.
        as_in_out = lambda name: np.ascontiguousarray(weights[f"{name}.weight"].T, dtype=np.float32)
        as_bias = lambda name: np.asarray(weights[f"{name}.bias"], dtype=np.float32)
        self._trunk = [(as_in_out(f"trunk.{i}"), as_bias(f"trunk.{i}")) for i in range(len(spec.hidden))]
        heads = ("value", "advantage") if spec.dueling else ("head",)
        self._heads = [(as_in_out(h), as_bias(h)) for h in heads]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float32).reshape(len(obs), -1)
        if self.spec.input_scale != 1.0:
            x = x * np.float32(self.spec.input_scale)
        for w, b in self._trunk:
            x = x @ w
            x += b
            np.maximum(x, 0.0, out=x)
        if self.spec.dueling:
            (wv, bv), (wa, ba) = self._heads
            values = head_values(self.spec, value=x @ wv + bv, advantage=x @ wa + ba)
        else:
            w, b = self._heads[0]
            values = head_values(self.spec, head=x @ w + b)
        return expected_q(self.spec, values)


# Inference: a batch of observations (B, ...) -> Q per action (B, A), numpy in and out.
QFunction = Callable[[np.ndarray], np.ndarray]


def make_inference(spec: NetSpec, weights: dict[str, np.ndarray]) -> QFunction:
    """obs batch -> Q (numpy), the fast way for this network: NumPy for an
    MLP, one-thread torch for a conv net (torch is imported only then)."""
    if not spec.conv:
        return NumpyQNetwork(spec, weights)
    from common.nets.torch_module import TorchInference

    return TorchInference(spec, weights)
