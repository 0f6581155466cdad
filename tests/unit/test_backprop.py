"""learner/backprop.py against autograd, and the Learner's update against one written with autograd and torch.optim."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from common.batch import SampledBatch, TransitionBatch
from common.config import LearnerConfig
from common.nets import NetSpec
from common.nets.torch_module import QNetwork
from learner import backprop
from learner.learner import Learner
from learner.variants.td import td_loss

torch.set_num_threads(1)

SPECS = {
    "one hidden layer": NetSpec(input_shape=(4,), num_actions=2, hidden=(16,)),
    "three hidden layers": NetSpec(input_shape=(6,), num_actions=3, hidden=(8, 16, 5)),
    "dueling": NetSpec(input_shape=(4,), num_actions=3, hidden=(16, 8), dueling=True),
}


def autograd_grads(net: QNetwork, x: torch.Tensor, grad_q: torch.Tensor, rows: int) -> dict[str, torch.Tensor]:
    net.zero_grad(set_to_none=True)
    q = net(x)[:rows]
    (q * grad_q).sum().backward()  # d/dq of this is grad_q: autograd backpropagates exactly grad_q
    return {name: p.grad.clone() for name, p in net.named_parameters()}


@pytest.mark.parametrize("name", list(SPECS))
@pytest.mark.parametrize("rows", [7, 12])  # some rows without gradient (the bootstrap's), or none
def test_forward_and_backward_match_autograd(name, rows):
    spec = SPECS[name]
    torch.manual_seed(0)
    net = QNetwork(spec)
    obs_shape = (2, 3) if spec.obs_dim == 6 else (spec.obs_dim,)  # a 2-D observation is flattened
    x = torch.randn(12, *obs_shape)
    grad_q = torch.randn(rows, spec.num_actions)
    expected = autograd_grads(net, x, grad_q, rows)
    net.zero_grad(set_to_none=True)
    with torch.no_grad():
        q, tape = backprop.forward(net, x)
        torch.testing.assert_close(q, net(x))
        backprop.backward(net, tape, grad_q, rows)
        for p in net.parameters():  # a second call overwrites the gradients rather than adding to them
            p.grad.fill_(123.0)
        backprop.backward(net, tape, grad_q, rows)
    for pname, p in net.named_parameters():
        torch.testing.assert_close(p.grad, expected[pname], rtol=1e-5, atol=1e-6, msg=pname)


def test_relu_gradient_is_zero_where_a_unit_was_off():
    """A hidden unit whose input is negative on every row gets no gradient."""
    net = QNetwork(NetSpec(input_shape=(2,), num_actions=2, hidden=(3,)))
    with torch.no_grad():
        net.trunk[0].weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]))
        net.trunk[0].bias.copy_(torch.tensor([0.0, 0.0, -100.0]))  # unit 2 is always off
        x = torch.rand(5, 2)
        q, tape = backprop.forward(net, x)
        backprop.backward(net, tape, torch.ones(5, 2), 5)
    assert torch.all(net.trunk[0].weight.grad[2] == 0) and net.trunk[0].bias.grad[2] == 0
    assert torch.all(net.trunk[0].weight.grad[:2] != 0)


# -- the Learner's whole update ------------------------------------------------


class FixedSource:
    def __init__(self, batches: list[SampledBatch]):
        self.batches, self.i = batches, 0

    def sample(self):
        self.i += 1
        return self.batches[(self.i - 1) % len(self.batches)]

    def update_priorities(self, sampled, priorities):
        pass


class NoPublisher:
    def publish(self, version, weights):
        pass


def sampled_batch(rng: np.random.Generator, n: int) -> SampledBatch:
    batch = TransitionBatch(
        obs=rng.normal(size=(n, 4)).astype(np.float32),
        action=rng.integers(0, 2, n).astype(np.int64),
        reward=rng.normal(size=n).astype(np.float32),
        next_obs=rng.normal(size=(n, 4)).astype(np.float32),
        discount=np.where(rng.random(n) < 0.2, 0.0, 0.97).astype(np.float32),
        priority=np.ones(n, np.float32),
        policy_version=np.zeros(n, np.int64),
    )
    return SampledBatch(shard=0, keys=np.arange(n), batch=batch, weights=rng.uniform(0.2, 1.0, n).astype(np.float32))


@pytest.mark.parametrize("double_dqn", [True, False])
@pytest.mark.parametrize("max_grad_norm", [0.05, 100.0])  # the clip active on every step, and never
@pytest.mark.parametrize("dueling, target_period, target_tau", [(False, 5, 1.0), (True, 2, 0.3)])  # hard copy; Polyak
def test_learner_updates_as_autograd_and_torch_adam_would(
    double_dqn, max_grad_norm, dueling, target_period, target_tau
):
    rng = np.random.default_rng(3)
    batches = [sampled_batch(rng, 16) for _ in range(4)]
    config = LearnerConfig(
        lr=1e-2,
        batch_size=16,
        hidden=[16, 16],
        target_period=target_period,
        target_tau=target_tau,
        dueling=dueling,
        double_dqn=double_dqn,
        huber_delta=1.0,
        max_grad_norm=max_grad_norm,
        device="cpu",
    )
    spec = NetSpec(input_shape=(4,), num_actions=2, hidden=(16, 16), dueling=dueling)
    learner = Learner(config, spec, FixedSource(batches), NoPublisher(), seed=0)
    online, target = copy.deepcopy(learner.online), copy.deepcopy(learner.target)
    opt = torch.optim.Adam(online.parameters(), lr=config.lr)
    for step in range(1, 13):
        sampled = batches[(step - 1) % len(batches)]
        b = {
            k: torch.from_numpy(getattr(sampled.batch, k)) for k in ("obs", "next_obs", "action", "reward", "discount")
        }
        q = online(b["obs"])
        with torch.no_grad():
            next_online, next_target = online(b["next_obs"]), target(b["next_obs"])
        loss, td_error, _, _ = td_loss(
            q,
            next_online,
            next_target,
            b["action"],
            b["reward"],
            b["discount"],
            torch.from_numpy(sampled.weights),
            double_dqn=double_dqn,
            huber_delta=1.0,
        )
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(online.parameters(), max_grad_norm)
        opt.step()
        if step % config.target_period == 0:
            with torch.no_grad():
                for t_param, o_param in zip(target.parameters(), online.parameters()):
                    t_param.copy_(target_tau * o_param + (1 - target_tau) * t_param)
        assert learner.step() is not None
        for (name, p), ref in zip(learner.online.named_parameters(), online.parameters()):
            torch.testing.assert_close(p, ref, rtol=1e-4, atol=1e-5, msg=f"step {step}: {name}")
    for p, ref in zip(learner.target.parameters(), target.parameters()):
        torch.testing.assert_close(p, ref, rtol=1e-4, atol=1e-5)
