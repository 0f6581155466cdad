"""The TD loss of (double) DQN with n-step returns and importance weights.

A pure function of tensors, so a test can check it against values worked out
by hand:

    target = reward + discount * Q_target(next_obs, a*)
    a*     = argmax_a Q_online(next_obs, a)   (double DQN)
           = argmax_a Q_target(next_obs, a)   (plain DQN)
    loss   = mean_i  w_i * huber(Q_online(obs_i, action_i) - target_i)

reward is already the discounted n-step return and discount is gamma^n, or 0
where the episode terminated, so terminal transitions do not bootstrap and
truncated ones do.

It also returns the loss's gradient with respect to q, worked out by hand
(the learner backpropagates it through the network itself, learner/backprop.py):

    d loss / d q[i, action_i] = w_i * clip(td_i, -delta, delta) / B,  0 elsewhere

since the Huber loss's derivative is its argument clipped to [-delta, delta].
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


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
) -> tuple[torch.Tensor, torch.Tensor, dict[str, float], torch.Tensor]:
    """Returns (loss, td_error per item, metrics, d loss / d q); autograd's
    gradients, where q requires them, flow only through q."""
    q_taken = q.gather(1, action[:, None]).squeeze(1)
    with torch.no_grad():
        chooser = next_q_online if double_dqn else next_q_target
        best = chooser.argmax(dim=1, keepdim=True)
        target = torch.addcmul(reward, discount, next_q_target.gather(1, best).squeeze(1))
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
