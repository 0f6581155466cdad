"""FusedAdam against torch.optim.Adam (the reference), and its state round trip."""

import numpy as np
import pytest
import torch

from learner.adam import FusedAdam


def _net(seed: int) -> torch.nn.Module:
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.ReLU(), torch.nn.Linear(16, 2))


def _loss(net: torch.nn.Module, step: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(step)
    x, y = torch.randn(32, 4, generator=g), torch.randn(32, 2, generator=g)
    return ((net(x) - y) ** 2).mean()


def _train_step(net: torch.nn.Module, opt, step: int) -> None:
    """One step of either optimiser (ours or torch's) on step's minibatch."""
    opt.zero_grad()
    _loss(net, step).backward()
    opt.step()


@pytest.mark.parametrize("lr", [1e-3, 2.3e-3, 0.05])
def test_matches_torch_adam_step_by_step(lr):
    ours, ref = _net(0), _net(0)
    opt, ref_opt = FusedAdam(ours.parameters(), lr=lr), torch.optim.Adam(ref.parameters(), lr=lr)
    for step in range(25):
        for net, o in ((ours, opt), (ref, ref_opt)):
            _train_step(net, o, step)
        for p, q in zip(ours.parameters(), ref.parameters()):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    for m, s in zip(opt.state(), ref_opt.state_dict()["state"].values()):
        np.testing.assert_allclose(m["exp_avg"], s["exp_avg"].numpy(), rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(m["exp_avg_sq"], s["exp_avg_sq"].numpy(), rtol=1e-5, atol=1e-9)
        assert m["step"].item() == 25.0


def test_changed_lr_applies_from_the_next_step():
    a, b = _net(1), _net(1)
    opt_a, opt_b = FusedAdam(a.parameters(), lr=1e-2), torch.optim.Adam(b.parameters(), lr=1e-2)
    for step in range(6):
        if step == 3:
            opt_a.lr = 1e-4
            opt_b.param_groups[0]["lr"] = 1e-4
        for net, o in ((a, opt_a), (b, opt_b)):
            _train_step(net, o, step)
    for p, q in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


def test_state_round_trip_continues_identically():
    a = _net(2)
    opt = FusedAdam(a.parameters(), lr=1e-2)
    for step in range(4):
        _train_step(a, opt, step)
    b = _net(3)
    b.load_state_dict(a.state_dict())
    opt_b = FusedAdam(b.parameters(), lr=1e-2)
    opt_b.load_state(opt.state())
    for net, o in ((a, opt), (b, opt_b)):
        _train_step(net, o, 9)
    for p, q in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda s: s[:-1], "expected 4 parameter states"),
        (lambda s: [{**s[0], "exp_avg": np.zeros((3, 3), np.float32)}, *s[1:]], "exp_avg must be an array of shape"),
        (lambda s: [{**s[0], "step": np.array([-1.0], np.float32)}, *s[1:]], "step must be one non-negative number"),
        (lambda s: [{**s[0], "step": np.array([np.nan], np.float32)}, *s[1:]], "step must be one non-negative number"),
        (lambda s: [{k: v for k, v in s[0].items() if k != "exp_avg_sq"}, *s[1:]], "exp_avg_sq must be"),
        (
            lambda s: [{**s[0], "exp_avg": np.full_like(s[0]["exp_avg"], np.nan)}, *s[1:]],
            "exp_avg must be finite floats",
        ),
        (lambda s: [{**s[0], "exp_avg_sq": -np.abs(s[0]["exp_avg_sq"]) - 1.0}, *s[1:]], "exp_avg_sq must be >= 0"),
    ],
)
def test_a_bad_state_is_refused_and_changes_nothing(damage, message):
    net = _net(4)
    opt = FusedAdam(net.parameters(), lr=1e-2)
    _train_step(net, opt, 0)
    before = opt.state()
    with pytest.raises(ValueError, match=message):
        opt.load_state(damage(before))
    for x, y in zip(before, opt.state()):
        for key in x:
            np.testing.assert_array_equal(x[key], y[key])


def test_empty_state_means_no_step_taken():
    net = _net(5)
    opt = FusedAdam(net.parameters(), lr=1e-2)
    _train_step(net, opt, 0)
    opt.load_state([])
    assert all(s["step"].item() == 0 and not s["exp_avg"].any() for s in opt.state())


def test_step_without_gradients_is_an_error():
    opt = FusedAdam(_net(6).parameters(), lr=1e-2)
    with pytest.raises(RuntimeError, match="no gradient"):
        opt.step()


@pytest.mark.parametrize("max_norm", [1e-3, 0.5, 1e6])  # always clips, sometimes, never
def test_clipping_inside_the_step_matches_clip_grad_norm_then_adam(max_norm):
    ours, ref = _net(7), _net(7)
    opt, ref_opt = FusedAdam(ours.parameters(), lr=1e-2), torch.optim.Adam(ref.parameters(), lr=1e-2)
    for step in range(15):
        opt.zero_grad()
        _loss(ours, step).backward()
        norm = opt.step(max_grad_norm=max_norm)
        ref_opt.zero_grad()
        _loss(ref, step).backward()
        ref_norm = torch.nn.utils.clip_grad_norm_(ref.parameters(), max_norm)
        ref_opt.step()
        torch.testing.assert_close(norm, ref_norm, rtol=1e-5, atol=1e-7)
        for p, q in zip(ours.parameters(), ref.parameters()):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
