"""The Q-network's shape and its NumPy forward pass.

The learner trains a torch module (common/torch_qnet.py); collectors and the
evaluator only need inference on tiny MLPs, which NumPy does in a few
microseconds without importing torch (220 MB per process). Both sides agree on
the parameter names below, so a weight snapshot is a plain name -> array map.

Parameter names: trunk.{i}.weight / trunk.{i}.bias for each hidden layer, then
head.weight / head.bias, or, for the dueling head, value.* and advantage.*.
Weights are (out, in) as in torch.nn.Linear.
"""

from __future__ import annotations

from common.errors import RefusedInput

from dataclasses import dataclass

import numpy as np


class WeightsError(RefusedInput):
    """A weight map that does not fit the network's shape."""


@dataclass(frozen=True)
class NetSpec:
    obs_dim: int
    num_actions: int
    hidden: tuple[int, ...]
    dueling: bool = False

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """Every parameter's name and shape, in a fixed order."""
        shapes: dict[str, tuple[int, ...]] = {}
        width = self.obs_dim
        for i, h in enumerate(self.hidden):
            shapes[f"trunk.{i}.weight"] = (h, width)
            shapes[f"trunk.{i}.bias"] = (h,)
            width = h
        heads = {"value": 1, "advantage": self.num_actions} if self.dueling else {"head": self.num_actions}
        for name, out in heads.items():
            shapes[f"{name}.weight"] = (out, width)
            shapes[f"{name}.bias"] = (out,)
        return shapes


class NumpyQNetwork:
    """Q(obs) for a batch of observations, from a weight map."""

    def __init__(self, spec: NetSpec, weights: dict[str, np.ndarray]):
        expected = spec.shapes()
        if set(weights) != set(expected):
            raise WeightsError(
                f"weights: expected parameters {sorted(expected)}, got {sorted(weights)}"
            )
        for name, shape in expected.items():
            value = weights[name]
            if not isinstance(value, np.ndarray) or value.dtype != np.float32:
                raise WeightsError(f"weights.{name}: expected a float32 array, got {type(value).__name__}")
            if tuple(value.shape) != shape:
                raise WeightsError(f"weights.{name}: expected shape {shape}, got {tuple(value.shape)}")
            if not np.all(np.isfinite(value)):
                raise WeightsError(f"weights.{name}: contains NaN or inf")
        self.spec = spec
        # Transposed once here so each forward pass is x @ W.
        as_in_out = lambda name: np.ascontiguousarray(weights[f"{name}.weight"].T, dtype=np.float32)
        as_bias = lambda name: np.asarray(weights[f"{name}.bias"], dtype=np.float32)
        self._trunk = [(as_in_out(f"trunk.{i}"), as_bias(f"trunk.{i}")) for i in range(len(spec.hidden))]
        heads = ("value", "advantage") if spec.dueling else ("head",)
        self._heads = [(as_in_out(h), as_bias(h)) for h in heads]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float32).reshape(len(obs), -1)
        for w, b in self._trunk:
            x = x @ w
            x += b
            np.maximum(x, 0.0, out=x)
        if self.spec.dueling:
            (wv, bv), (wa, ba) = self._heads
            value = x @ wv + bv
            adv = x @ wa + ba
            return value + adv - adv.mean(axis=1, keepdims=True)
        w, b = self._heads[0]
        return x @ w + b
