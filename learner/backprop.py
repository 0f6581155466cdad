"""The MLP's forward and backward passes written out: the learner's fast path. More: docs/modules.md."""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from common.nets import dueling_grads, dueling_q
from common.nets.torch_module import QNetwork


@torch.no_grad()
def forward(net: QNetwork, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Q-values of x, and the tape: the input of every trunk layer, then the
    last hidden activation (the head's input)."""
    h = net.features(x)  # for an MLP: the input as float, scaled, flattened
    tape = [h]
    for layer in _trunk(net):
        h = F.linear(h, layer.weight, layer.bias).relu_()
        tape.append(h)
    if net.spec.dueling:
        q = dueling_q(
            F.linear(h, net.value.weight, net.value.bias), F.linear(h, net.advantage.weight, net.advantage.bias)
        )
    else:
        q = F.linear(h, net.head.weight, net.head.bias)
    return q, tape


@torch.no_grad()
def backward(net: QNetwork, tape: list[torch.Tensor], grad_q: torch.Tensor, rows: int) -> None:
    """Set every parameter's .grad to d loss / d parameter, where grad_q [rows,
    num_actions] is d loss / d q for the first `rows` rows forward() saw."""
    h = tape[-1][:rows]
    if net.spec.dueling:
        grad_value, grad_advantage = dueling_grads(grad_q)
        _linear_grads(net.value, grad_value, h)
        _linear_grads(net.advantage, grad_advantage, h)
        grad_h = torch.addmm(grad_value @ net.value.weight, grad_advantage, net.advantage.weight)
    else:
        _linear_grads(net.head, grad_q, h)
        grad_h = grad_q @ net.head.weight
    trunk = _trunk(net)
    for i in range(len(trunk) - 1, -1, -1):
        # Through the ReLU: its output is > 0 exactly where its input was.
        grad_z = torch.ops.aten.threshold_backward(grad_h, tape[i + 1][:rows], 0)
        layer = trunk[i]
        _linear_grads(layer, grad_z, tape[i][:rows])
        if i > 0:
            grad_h = grad_z @ layer.weight


def _trunk(net: QNetwork) -> Sequence[nn.Linear]:
    """The trunk, typed as the linear layers it holds (an nn.ModuleList is typed as holding Modules); no copy."""
    return cast(Sequence[nn.Linear], net.trunk)


def _linear_grads(layer: nn.Linear, grad_out: torch.Tensor, layer_input: torch.Tensor) -> None:
    """y = x W^T + b:  dW = dy^T x,  db = sum over rows of dy (into the existing .grad)."""
    for p in (layer.weight, layer.bias):
        if p.grad is None:
            p.grad = torch.empty_like(p)
    torch.mm(grad_out.t(), layer_input, out=layer.weight.grad)
    torch.sum(grad_out, dim=0, out=layer.bias.grad)
