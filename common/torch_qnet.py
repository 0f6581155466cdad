"""The torch Q-network the learner trains (MLP or dueling MLP).

Its parameter names and shapes are those of `NetSpec.shapes()`, so
`weights_of(module)` is exactly what `NumpyQNetwork` reads.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from common.qnet import NetSpec


class QNetwork(nn.Module):
    def __init__(self, spec: NetSpec):
        super().__init__()
        self.spec = spec
        widths = (spec.obs_dim, *spec.hidden)
        self.trunk = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        if spec.dueling:
            self.value = nn.Linear(widths[-1], 1)
            self.advantage = nn.Linear(widths[-1], spec.num_actions)
        else:
            self.head = nn.Linear(widths[-1], spec.num_actions)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.flatten(1)
        for layer in self.trunk:
            x = torch.relu(layer(x))
        if self.spec.dueling:
            adv = self.advantage(x)
            return self.value(x) + adv - adv.mean(dim=1, keepdim=True)
        return self.head(x)


def weights_of(module: nn.Module) -> dict[str, np.ndarray]:
    """A name -> float32 array copy of the module's parameters (CPU)."""
    return {
        name: tensor.detach().to("cpu", torch.float32).numpy().copy()
        for name, tensor in module.state_dict().items()
    }


def load_weights(module: nn.Module, arrays: dict[str, np.ndarray]) -> None:
    device = next(module.parameters()).device
    module.load_state_dict({name: torch.from_numpy(np.asarray(a)).to(device) for name, a in arrays.items()})
