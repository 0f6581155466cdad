"""The torch Q-network (every architecture of `NetSpec`), and conv-net inference. More: docs/modules.md."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from common.nets import NetSpec, check_weights, expected_q, head_values


class QNetwork(nn.Module):
    def __init__(self, spec: NetSpec):
        super().__init__()
        self.spec = spec
        channels = spec.input_shape[0] if spec.conv else 0
        self.conv = nn.ModuleList()
        for out, k, s in spec.conv:
            self.conv.append(nn.Conv2d(channels, out, k, stride=s))
            channels = out
        widths = (spec.feature_width, *spec.hidden)
        self.trunk = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        n = spec.outputs_per_action
        if spec.dueling:
            self.value = nn.Linear(widths[-1], n)
            self.advantage = nn.Linear(widths[-1], spec.num_actions * n)
        else:
            self.head = nn.Linear(widths[-1], spec.num_actions * n)

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """The input converted (float, scaled) and through the conv layers, flattened."""
        x = obs if obs.dtype == torch.float32 else obs.to(torch.float32)
        if self.spec.input_scale != 1.0:
            x = x * self.spec.input_scale
        for layer in self.conv:
            x = torch.relu(layer(x))
        return x.flatten(1)

    def quantiles(self, obs: torch.Tensor) -> torch.Tensor:
        """The head's values: [B, A, N] quantiles for QR-DQN, else Q [B, A]."""
        x = self.features(obs)
        for layer in self.trunk:
            x = torch.relu(layer(x))
        if self.spec.dueling:
            return head_values(self.spec, value=self.value(x), advantage=self.advantage(x))
        return head_values(self.spec, head=self.head(x))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Q [B, A] (for QR-DQN the mean of each action's quantiles)."""
        return expected_q(self.spec, self.quantiles(obs))


def weights_of(module: nn.Module) -> dict[str, np.ndarray]:
    """A name -> float32 array copy of the module's parameters (CPU)."""
    return {
        name: tensor.detach().to("cpu", torch.float32).numpy().copy() for name, tensor in module.state_dict().items()
    }


def load_weights(module: nn.Module, arrays: dict[str, np.ndarray]) -> None:
    device = next(module.parameters()).device
    module.load_state_dict({name: torch.from_numpy(np.asarray(a)).to(device) for name, a in arrays.items()})


class TorchInference:
    """Q(obs) of any NetSpec in one-thread CPU torch, numpy in and out: what a
    collector or evaluator of an image env runs."""

    def __init__(self, spec: NetSpec, weights: dict[str, np.ndarray]):
        check_weights(spec, weights)
        torch.set_num_threads(1)  # one core per actor: 2 cores, many processes
        self.spec = spec
        self.module = QNetwork(spec)
        load_weights(self.module, weights)
        self.module.eval()

    @torch.inference_mode()
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.module(torch.from_numpy(np.ascontiguousarray(obs))).numpy()
