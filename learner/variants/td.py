"""The expected-value head's loss: (double) DQN's TD error, n-step and importance-weighted. More: docs/modules.md."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from common.config import LearnerConfig
from common.nets import NetSpec


def bootstrap_action(next_q_online: torch.Tensor | None, next_q_target: torch.Tensor, double_dqn: bool) -> torch.Tensor:
    """a* per item: the online net's argmax (double DQN), else the target's."""
    if double_dqn:
        assert next_q_online is not None, "double DQN needs the online net's next Q"
        return next_q_online.argmax(dim=1)
    return next_q_target.argmax(dim=1)


def bootstrap_policy(
    best: torch.Tensor, num_actions: int, epsilon: float, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """[B, A]: the epsilon-greedy policy around a* whose value the bootstrap
    takes, (1 - epsilon) on a* and epsilon spread evenly over all actions.
    epsilon 0 is Q-learning's max; epsilon > 0 is expected SARSA toward the
    epsilon-greedy policy, whose fixed point is the best epsilon-soft policy's
    Q: a run scored at an epsilon learns the values of acting at it."""
    probs = torch.full((len(best), num_actions), epsilon / num_actions, dtype=dtype, device=best.device)
    return probs.scatter_add_(1, best[:, None], torch.full_like(probs[:, :1], 1.0 - epsilon))


def bootstrap_value(next_target: torch.Tensor, best: torch.Tensor, epsilon: float) -> torch.Tensor:
    """The target head's outputs at next_obs under the bootstrap's policy, for
    any head: next_target [B, A] (Q-values, -> [B]) or [B, A, N] (C51's
    probabilities, -> [B, N], their mixture). At epsilon 0 a gather at a*, as
    DQN's; else the actions' outputs weighted by bootstrap_policy."""
    if epsilon == 0.0:
        index = best.view(-1, 1, *([1] * (next_target.dim() - 2))).expand(-1, 1, *next_target.shape[2:])
        return next_target.gather(1, index).squeeze(1)
    policy = bootstrap_policy(best, next_target.shape[1], epsilon, next_target.dtype)
    return (policy.view(*policy.shape, *([1] * (next_target.dim() - 2))) * next_target).sum(dim=1)


# A minibatch's columns the losses read besides the Q-values, in their order:
# action, reward, discount (gamma^n, 0 past a terminal), importance weight.
ItemColumns = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def td_loss(
    q: torch.Tensor,
    next_q_online: torch.Tensor,
    next_q_target: torch.Tensor,
    action: torch.Tensor,
    reward: torch.Tensor,
    discount: torch.Tensor,
    weights: torch.Tensor,
    double_dqn: bool = True,
    huber_delta: float = 1.0,
    bootstrap_epsilon: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor, dict[str, float], torch.Tensor]:
    """target = reward + discount * sum_a pi(a | next_obs) Q_target(next_obs, a),
    pi the bootstrap's policy (bootstrap_policy: greedy on a* for DQN).
    Returns (loss, td_error per item, metrics, d loss / d q); autograd's
    gradients, where q requires them, flow only through q."""
    q_taken = q.gather(1, action[:, None]).squeeze(1)
    with torch.no_grad():
        best = bootstrap_action(next_q_online, next_q_target, double_dqn)
        target = torch.addcmul(reward, discount, bootstrap_value(next_q_target, best, bootstrap_epsilon))
    td_error = q_taken - target
    per_item = F.huber_loss(q_taken, target, reduction="none", delta=huber_delta)
    loss = (weights * per_item).mean()
    metrics = {
        "losses/td_loss": float(loss.detach()),
        "losses/q_mean": float(q_taken.detach().mean()),
        "losses/abs_td_mean": float(td_error.detach().abs().mean()),
    }
    with torch.no_grad():
        grad_taken = td_error.clamp(-huber_delta, huber_delta).mul_(weights).div_(len(weights))
        grad_q = torch.zeros_like(q).scatter_(1, action[:, None], grad_taken[:, None])
    return loss, td_error.detach(), metrics, grad_q


class TemporalDifference:
    """The Huber TD loss of (double) DQN: the variant for an expected-value head."""

    def __init__(self, double_dqn: bool = True, huber_delta: float = 1.0, bootstrap_epsilon: float = 0.0):
        self.double_dqn, self.huber_delta, self.bootstrap_epsilon = double_dqn, huber_delta, bootstrap_epsilon

    @classmethod
    def of(cls, spec: NetSpec, config: LearnerConfig) -> TemporalDifference:
        return cls(config.double_dqn, config.huber_delta, config.bootstrap_epsilon)

    def loss(
        self, outputs: torch.Tensor, next_q_online: torch.Tensor | None, next_target: torch.Tensor, items: ItemColumns
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, float]]:
        next_q = next_q_online if next_q_online is not None else next_target
        loss, td_error, metrics, _ = td_loss(
            outputs,
            next_q,
            next_target,
            *items,
            double_dqn=self.double_dqn,
            huber_delta=self.huber_delta,
            bootstrap_epsilon=self.bootstrap_epsilon,
        )
        return loss, td_error.abs(), metrics
