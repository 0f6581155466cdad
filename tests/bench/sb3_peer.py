"""Stable-Baselines3 DQN on CartPole-v1 with the rl-zoo settings, timed to solve.

    python tests/bench/sb3_peer.py --seed 0        (prints one JSON line)

The peer side of solve_time.py, with qfleet's criterion. Every 2,500 env
steps a greedy screening evaluation of 20 episodes runs on its own env; one
with a mean return >= 475 is confirmed at once on 100 fresh episodes (reset
from seeds no screening uses), and the run is solved at the first
confirmation with a mean >= 475. Its time to solve is counted from this
process's start (imports included, as qfleet's is from its command's start)
to the end of that confirmation, with the time spent evaluating (screening
and confirming) taken out. rl-zoo trains for 50k steps; an unsolved run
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
from zoo import zoo  # noqa: E402

ZOO = zoo("CartPole-v1")  # rl-baselines3-zoo, hyperparams/dqn.yml (tests/bench/zoo.py)
ZOO_STEPS = ZOO.pop("n_timesteps")
EVAL_EVERY, EVAL_EPISODES, TARGET = 2_500, 20, 475.0
CONFIRM_EPISODES, CONFIRM_SEED_OFFSET = 100, 1_000_000  # as qfleet's run.confirm_episodes and its evaluator


class SolveClock(BaseCallback):
    """Screens every `eval_every` env steps and confirms a screening at the
    target (qfleet's criterion); stops training once a confirmation reaches
    it. time_to_solve_s: from `start` to that moment, evaluation time out."""

    def __init__(self, eval_env, seed: int, target: float = TARGET, eval_every: int = EVAL_EVERY, start: float = START):
        super().__init__()
        self.eval_env, self.seed, self.target, self.eval_every, self.start = eval_env, seed, target, eval_every, start
        self.eval_s = 0.0
        self.time_to_solve_s: float | None = None
        self.evals: list[tuple[int, float]] = []
        self.confirmations: list[tuple[int, float]] = []

    def _mean_return(self, seed: int, episodes: int) -> float:
        self.eval_env.reset(seed=seed)
        mean, _ = evaluate_policy(self.model, self.eval_env, n_eval_episodes=episodes, deterministic=True)
        return round(float(mean), 2)

    def _on_step(self) -> bool:
        if self.num_timesteps % self.eval_every:
            return True
        began = time.time()
        mean = self._mean_return(self.seed + len(self.evals), EVAL_EPISODES)
        self.evals.append((self.num_timesteps, mean))
        if mean >= self.target:
            seed = self.seed + CONFIRM_SEED_OFFSET + len(self.confirmations) * CONFIRM_EPISODES
            confirmed = self._mean_return(seed, CONFIRM_EPISODES)
            self.confirmations.append((self.num_timesteps, confirmed))
            if confirmed >= self.target:
                self.time_to_solve_s = began - self.start - self.eval_s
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
    print(
        json.dumps(
            {
                "seed": args.seed,
                "solved": clock.time_to_solve_s is not None,
                "time_to_solve_s": clock.time_to_solve_s,
                "env_steps": model.num_timesteps,
                "updates": model._n_updates,
                "eval_s": clock.eval_s,
                "evals": clock.evals,
                "confirmations": clock.confirmations,
            }
        )
    )


if __name__ == "__main__":
    main()
