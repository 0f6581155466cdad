"""The categorical head's loss: C51's cross-entropy with the target distribution projected onto the support (Bellemare et al. 2017), n-step and weighted. More: docs/modules.md."""

from __future__ import annotations

import torch

from common.config import LearnerConfig
from common.nets import NetSpec
from learner.variants.td import ItemColumns, bootstrap_action, bootstrap_value


def categorical_projection(
    next_probs: torch.Tensor, reward: torch.Tensor, discount: torch.Tensor, support: torch.Tensor
) -> torch.Tensor:
    """The distribution of reward + discount * Z, Z ~ next_probs on `support`,
    put back on the support: each shifted atom's mass split between the two
    atoms around it in proportion to how near it lands (clipped to
    [v_min, v_max]). next_probs [B, N], reward and discount [B] (discount
    gamma^n, 0 past a terminal: all the mass then on the reward), support [N]
    evenly spaced. Returns [B, N], each row summing to 1."""
    batch, n = next_probs.shape
    v_min, v_max = float(support[0]), float(support[-1])
    dz = (v_max - v_min) / (n - 1)
    shifted = (reward[:, None] + discount[:, None] * support[None, :]).clamp(v_min, v_max)
    b = (shifted - v_min) / dz  # where each atom lands, in atoms
    lower, upper = b.floor().long().clamp(0, n - 1), b.ceil().long().clamp(0, n - 1)
    # An atom landing exactly on one (lower == upper) would split nothing
    # either way: its whole mass goes to that atom.
    to_lower = next_probs * (upper.to(b.dtype) - b + (lower == upper).to(b.dtype))
    to_upper = next_probs * (b - lower.to(b.dtype))
    rows = (torch.arange(batch, device=next_probs.device) * n)[:, None]
    projected = torch.zeros(batch * n, dtype=next_probs.dtype, device=next_probs.device)
    projected.index_add_(0, (lower + rows).reshape(-1), to_lower.reshape(-1))
    projected.index_add_(0, (upper + rows).reshape(-1), to_upper.reshape(-1))
    return projected.view(batch, n)


def categorical_loss(
    logits: torch.Tensor,
    next_q_online: torch.Tensor | None,
    next_logits_target: torch.Tensor,
    action: torch.Tensor,
    reward: torch.Tensor,
    discount: torch.Tensor,
    weights: torch.Tensor,
    support: torch.Tensor,
    double_dqn: bool = True,
    bootstrap_epsilon: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor, dict[str, float]]:
    """C51's loss:

        p(s, a)    = softmax(logits[b, action_b])              (online, N atoms)
        a*         = argmax_a E[Z(next_obs, a)]                 (online net for double DQN, else target)
        m          = projection of reward + discount * Z, Z ~ softmax(next_logits_target[b, a*])
                     (with bootstrap_epsilon, Z ~ the mixture sum_a pi(a) softmax(next_logits_target[b, a]),
                     pi epsilon-greedy around a*: the projection is linear, so the mixture is exact)
        loss_b     = - sum_i m_i log p_i;   loss = mean_b w_b * loss_b

    logits [B, A, N] (requires grad), next_q_online [B, A], next_logits_target
    [B, A, N]. Returns (loss, loss_b per item: the priority of its
    transition, as Rainbow's, metrics)."""
    n = logits.shape[-1]
    taken = logits.gather(1, action[:, None, None].expand(-1, 1, n)).squeeze(1)  # [B, N]
    log_p = taken.log_softmax(dim=-1)
    with torch.no_grad():
        next_probs = next_logits_target.softmax(dim=-1)  # [B, A, N]
        next_q_target = (next_probs * support).sum(dim=-1)
        best = bootstrap_action(next_q_online, next_q_target, double_dqn)
        target = categorical_projection(bootstrap_value(next_probs, best, bootstrap_epsilon), reward, discount, support)
    per_item = -(target * log_p).sum(dim=-1)
    loss = (weights * per_item).mean()
    with torch.no_grad():
        q_taken = (log_p.exp() * support).sum(dim=-1)
        target_mean = (target * support).sum(dim=-1)
    metrics = {
        "losses/td_loss": float(loss.detach()),
        "losses/q_mean": float(q_taken.mean()),
        "losses/abs_td_mean": float((q_taken - target_mean).abs().mean()),
    }
    return loss, per_item.detach(), metrics


class Categorical:
    """C51: the variant for a head of N atoms' logits per action on a fixed support."""

    def __init__(self, support: torch.Tensor, double_dqn: bool = True, bootstrap_epsilon: float = 0.0):
        self.support, self.double_dqn, self.bootstrap_epsilon = support, double_dqn, bootstrap_epsilon

    @classmethod
    def of(cls, spec: NetSpec, config: LearnerConfig) -> Categorical:
        return cls(torch.from_numpy(spec.support()), config.double_dqn, config.bootstrap_epsilon)

    def loss(
        self, outputs: torch.Tensor, next_q_online: torch.Tensor | None, next_target: torch.Tensor, items: ItemColumns
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, float]]:
        support = self.support.to(outputs.device)
        return categorical_loss(
            outputs,
            next_q_online,
            next_target,
            *items,
            support,
            double_dqn=self.double_dqn,
            bootstrap_epsilon=self.bootstrap_epsilon,
        )
