"""`FusedAdam`: the learner's optimiser, torch's fused Adam kernel without torch.optim. More: docs/modules.md."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import torch

MOMENT_KEYS = ("exp_avg", "exp_avg_sq")


class FusedAdam:
    def __init__(
        self,
        params: Iterable[torch.nn.Parameter],
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ):
        self.params: list[torch.Tensor] = list(params)
        if not self.params:
            raise ValueError("FusedAdam: no parameters to optimise")
        self.lr, (self.beta1, self.beta2), self.eps = lr, betas, eps
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]
        # One float32 step counter per parameter, on its device: the kernel's contract.
        self.steps = [torch.zeros((), dtype=torch.float32, device=p.device) for p in self.params]

    @torch.no_grad()
    def step(self, max_grad_norm: float | None = None) -> torch.Tensor | None:
        """One Adam step; with max_grad_norm, on the gradients scaled down (all
        by one factor) to that total L2 norm if above it. Returns the total
        norm before clipping (None without max_grad_norm)."""
        grads = [p.grad for p in self.params if p.grad is not None]
        if len(grads) < len(self.params):
            raise RuntimeError("FusedAdam.step: a parameter has no gradient (call backward() first)")
        norm = scale = None
        if max_grad_norm is not None:
            norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
            scale = torch.clamp(norm / max_grad_norm, min=1.0)  # the kernel divides by it
        torch._foreach_add_(self.steps, 1)
        torch._fused_adam_(
            self.params,
            grads,
            self.exp_avg,
            self.exp_avg_sq,
            [],
            self.steps,
            lr=self.lr,
            beta1=self.beta1,
            beta2=self.beta2,
            weight_decay=0.0,
            eps=self.eps,
            amsgrad=False,
            maximize=False,
            grad_scale=scale,
            found_inf=None,
        )
        return norm

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def state(self) -> list[dict[str, np.ndarray]]:
        """Adam's moments and step count per parameter, as float32 arrays."""
        return [
            {
                "exp_avg": m.detach().cpu().numpy().copy(),
                "exp_avg_sq": v.detach().cpu().numpy().copy(),
                "step": s.cpu().numpy().reshape(1).astype(np.float32),
            }
            for m, v, s in zip(self.exp_avg, self.exp_avg_sq, self.steps)
        ]

    def check_state(self, state: list[Any]) -> None:
        """Raise ValueError unless `state` fits these parameters (an empty list: no step taken yet)."""
        if len(state) not in (0, len(self.params)) or not all(isinstance(s, dict) for s in state):
            raise ValueError(f"expected {len(self.params)} parameter states, got {len(state)}")
        for i, (p, s) in enumerate(zip(self.params, state)):
            for key in MOMENT_KEYS:
                if not isinstance(s.get(key), np.ndarray) or s[key].shape != tuple(p.shape):
                    raise ValueError(f"parameter {i}: {key} must be an array of shape {tuple(p.shape)}")
                if s[key].dtype.kind != "f" or not np.isfinite(s[key]).all():
                    raise ValueError(f"parameter {i}: {key} must be finite floats")
            if (s["exp_avg_sq"] < 0).any():  # a mean of squares: a negative one gives NaN steps
                raise ValueError(f"parameter {i}: exp_avg_sq must be >= 0")
            step = s.get("step")
            if not isinstance(step, np.ndarray) or step.size != 1 or not np.isfinite(step).all() or step.item() < 0:
                raise ValueError(f"parameter {i}: step must be one non-negative number")

    def load_state(self, state: list[Any]) -> None:
        """Continue from `state()`; checks first, so a bad state changes nothing."""
        self.check_state(state)
        if not state:
            state = [
                {"exp_avg": np.zeros(p.shape), "exp_avg_sq": np.zeros(p.shape), "step": np.zeros(1)}
                for p in self.params
            ]
        self.exp_avg = [
            torch.as_tensor(s["exp_avg"], dtype=p.dtype).to(p.device).clone() for p, s in zip(self.params, state)
        ]
        self.exp_avg_sq = [
            torch.as_tensor(s["exp_avg_sq"], dtype=p.dtype).to(p.device).clone() for p, s in zip(self.params, state)
        ]
        self.steps = [
            torch.tensor(float(s["step"].item()), dtype=torch.float32, device=p.device)
            for p, s in zip(self.params, state)
        ]
