"""Stable-Baselines3 DQN on CartPole-v1 with the rl-zoo settings, timed to solve.

    python tests/bench/sb3_peer.py --seed 0        (prints one JSON line)

The peer side of solve_time.py. Every 2,500 env steps a greedy evaluation
of 20 episodes runs on its own env; the run is solved at the first one with
a mean return >= 475. Its time to solve is counted from this process's start
(imports included, as qfleet's is from its command's start) with the time
spent evaluating taken out. rl-zoo trains for 50k steps; an unsolved run
continues with the final epsilon, up to --max-steps.
"""

from __future__ import annotations

import time

START = time.time()  # before the imports: torch and SB3 take seconds

import argparse  # noqa: E402
import json  # noqa: E402

import gymnasium as gym  # noqa: E402
from stable_baselines3 import DQN  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.evaluation import evaluate_policy  # noqa: E402

# rl-baselines3-zoo, hyperparams/dqn.yml, CartPole-v1
ZOO = dict(
    learning_rate=2.3e-3, batch_size=64, buffer_size=100_000, learning_starts=1000, gamma=0.99,
    target_update_interval=10, train_freq=256, gradient_steps=128, exploration_fraction=0.16,
    exploration_final_eps=0.04, policy_kwargs=dict(net_arch=[256, 256]),
)
ZOO_STEPS = 50_000
EVAL_EVERY, EVAL_EPISODES, TARGET = 2_500, 20, 475.0


class SolveClock(BaseCallback):
    def __init__(self, eval_env, seed: int):
        super().__init__()
        self.eval_env, self.seed = eval_env, seed
        self.eval_s = 0.0
        self.time_to_solve_s: float | None = None
        self.evals: list[tuple[int, float]] = []

    def _on_step(self) -> bool:
        if self.num_timesteps % EVAL_EVERY:
            return True
        began = time.time()
        self.eval_env.reset(seed=self.seed + len(self.evals))
        mean, _ = evaluate_policy(self.model, self.eval_env, n_eval_episodes=EVAL_EPISODES, deterministic=True)
        self.evals.append((self.num_timesteps, float(mean)))
        if mean >= TARGET:
            self.time_to_solve_s = began - START - self.eval_s
        self.eval_s += time.time() - began
        return self.time_to_solve_s is None


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=200_000)
    args = parser.parse_args()
    model = DQN("MlpPolicy", gym.make("CartPole-v1"), seed=args.seed, device="cpu", verbose=0, **ZOO)
    clock = SolveClock(gym.make("CartPole-v1"), args.seed)
    model.learn(ZOO_STEPS, callback=clock)
    while clock.time_to_solve_s is None and model.num_timesteps < args.max_steps:
        model.learn(25_000, callback=clock, reset_num_timesteps=False)
    print(json.dumps({
        "seed": args.seed, "solved": clock.time_to_solve_s is not None, "time_to_solve_s": clock.time_to_solve_s,
        "env_steps": model.num_timesteps, "updates": model._n_updates, "eval_s": clock.eval_s, "evals": clock.evals,
    }))


if __name__ == "__main__":
    main()
