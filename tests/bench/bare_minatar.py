"""A bare single-process double DQN on MinAtar, timed to a greedy return: the baseline of minatar_bench.py.

    python tests/bench/bare_minatar.py --seed 0 [--game Breakout-v1] [--target 5]   (prints one JSON line)

One process, one torch thread, the textbook loop (CleanRL's dqn.py shape): an
env step, an ε-greedy action from the online network, a uniform replay of
numpy arrays, and every `train_freq` steps one double-DQN update (Huber loss,
torch.optim.Adam, gradient clipping, a hard target copy). The network and
the settings are those of deploy/configs/minatar-breakout.toml (the same
QNetwork module, the small CNN), the ones a comparison can share: batch,
learning rate, gamma, replay size, samples per transition. Every
`--eval-every-s` of training time, 20 greedy episodes; the run is done at
the first evaluation whose mean reaches the target. Its time is counted
from this process's start (imports included, as qfleet's is from its
command's start) to the start of that evaluation, evaluation time excluded
(qfleet's evaluations run beside its training, so theirs count).
"""

from __future__ import annotations

import time

START = time.time()  # before the imports: torch takes seconds

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from common.config import EnvConfig, load  # noqa: E402
from common.envs import make_vec  # noqa: E402
from common.nets import NetSpec, architecture  # noqa: E402
from common.nets.torch_module import QNetwork  # noqa: E402
from common.spaces import obs_spec_of  # noqa: E402

CONFIG = Path(__file__).resolve().parent / "configs" / "minatar-breakout-race.toml"


def evaluate(net: QNetwork, spec, env_config: EnvConfig, episodes: int, seed: int) -> float:
    envs = make_vec(env_config, episodes, evaluation=True)
    raw, _ = envs.reset(seed=seed)
    returns, running = np.zeros(episodes), np.ones(episodes, bool)
    with torch.inference_mode():
        for _ in range(10_000):
            q = net(torch.from_numpy(spec.to_frames(raw)))
            raw, reward, term, trunc, _ = envs.step(q.argmax(1).numpy())
            returns += np.where(running, reward, 0.0)
            running &= ~(term | trunc)
            if not running.any():
                break
    envs.close()
    return float(returns.mean())


class Ring:
    """The uniform replay: numpy arrays of `capacity` transitions, the oldest overwritten."""

    def __init__(self, capacity: int, obs_shape: tuple[int, ...]):
        self.capacity, self.stored = capacity, 0
        self.obs = np.zeros((capacity, *obs_shape), np.uint8)
        self.next_obs = np.zeros_like(self.obs)
        self.action = np.zeros(capacity, np.int64)
        self.reward = np.zeros(capacity, np.float32)
        self.done = np.zeros(capacity, np.float32)

    def add(self, obs: np.ndarray, next_obs: np.ndarray, action: int, reward: float, done: float) -> None:
        i = self.stored % self.capacity
        self.obs[i], self.next_obs[i], self.action[i], self.reward[i], self.done[i] = (
            obs,
            next_obs,
            action,
            reward,
            done,
        )
        self.stored += 1

    def sample(self, rng: np.random.Generator, n: int) -> tuple[torch.Tensor, ...]:
        """n transitions drawn uniformly (with replacement): obs, next_obs, action, reward, done."""
        idx = rng.integers(0, min(self.stored, self.capacity), n)
        columns = (self.obs, self.next_obs, self.action, self.reward, self.done)
        return tuple(torch.from_numpy(c[idx]) for c in columns)


def update(online: QNetwork, target_net: QNetwork, optimizer, batch: tuple[torch.Tensor, ...], gamma: float, l) -> None:
    """One double-DQN step on the batch: Huber loss, gradient clipping, Adam."""
    b_obs, b_next, b_action, b_reward, b_done = batch
    with torch.no_grad():
        best = online(b_next).argmax(1, keepdim=True)
        bootstrap = target_net(b_next).gather(1, best).squeeze(1)
        y = b_reward + gamma * (1 - b_done) * bootstrap
    q = online(b_obs).gather(1, b_action[:, None]).squeeze(1)
    loss = F.huber_loss(q, y, delta=l.huber_delta)
    optimizer.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(online.parameters(), l.max_grad_norm)
    optimizer.step()


def arguments() -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--game", default=None, help="MinAtar game (default: the config's)")
    parser.add_argument("--target", type=float, default=None)
    parser.add_argument("--max-s", type=float, default=300.0, help="training time budget")
    parser.add_argument("--eval-every-s", type=float, default=None)
    parser.add_argument("--set", action="append", default=[], help="a config override, as qfleet train takes it")
    return parser.parse_args()


def main() -> None:
    args = arguments()
    config = load(CONFIG, [*([f"env.id=MinAtar/{args.game}"] if args.game else []), *args.set])
    a, r, l, run = config.actors, config.replay, config.learner, config.run
    target = args.target if args.target is not None else run.target_return
    eval_every_s = args.eval_every_s if args.eval_every_s is not None else max(run.eval_period_s, 2.0)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    env = make_vec(config.env, 1)
    spec = obs_spec_of(env.single_observation_space, config.env.frame_stack, config.env.image_layout, config.env.id)
    actions = int(env.single_action_space.n)
    net_spec = NetSpec(
        spec.obs_shape, actions, tuple(l.hidden), l.dueling, architecture(l.network, spec.obs_shape), spec.scale
    )
    online, target_net = QNetwork(net_spec), QNetwork(net_spec)
    target_net.load_state_dict(online.state_dict())
    optimizer = torch.optim.Adam(online.parameters(), lr=l.lr)
    # The same replay ratio as qfleet's rate limiter: samples_per_insert = batch / train_freq.
    train_freq = max(1, round(l.batch_size / r.samples_per_insert))
    replay = Ring(r.capacity, spec.obs_shape)
    raw, _ = env.reset(seed=args.seed)
    obs = spec.to_frames(raw)
    steps = updates = 0
    eval_s, last_eval, evals = 0.0, time.time(), []
    just_reset = False
    epsilon_of = lambda t: max(
        a.linear_end, a.linear_start + (a.linear_end - a.linear_start) * t / a.linear_decay_steps
    )
    while time.time() - START - eval_s < args.max_s:
        if rng.random() < epsilon_of(steps):
            action = int(rng.integers(actions))
        else:
            with torch.inference_mode():
                action = int(online(torch.from_numpy(obs)).argmax(1))
        raw, reward, term, trunc, _ = env.step(np.array([action]))
        next_obs = spec.to_frames(raw)
        if not just_reset:  # the step after an episode's end only resets it (next-step autoreset)
            replay.add(obs[0], next_obs[0], action, reward[0], float(term[0]))
            steps += 1
        just_reset = bool(term[0] or trunc[0])
        obs = next_obs
        if replay.stored >= r.min_size and steps % train_freq == 0:
            update(online, target_net, optimizer, replay.sample(rng, l.batch_size), a.gamma, l)
            updates += 1
            if updates % l.target_period == 0:
                target_net.load_state_dict(online.state_dict())
        if time.time() - last_eval >= eval_every_s and replay.stored >= r.min_size:
            began = time.time()
            mean = evaluate(online, spec, config.env, run.eval_episodes, seed=10_000 + len(evals))
            evals.append({"t_s": began - START - eval_s, "steps": steps, "updates": updates, "mean_return": mean})
            eval_s += time.time() - began
            last_eval = time.time()
            if mean >= target:
                break
    solved = bool(evals) and evals[-1]["mean_return"] >= target
    result = {"seed": args.seed, "solved": solved, "time_to_target_s": evals[-1]["t_s"] if solved else None}
    print(json.dumps({**result, "env_steps": steps, "updates": updates, "train_freq": train_freq, "evals": evals}))


if __name__ == "__main__":
    main()
