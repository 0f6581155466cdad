"""rl-baselines3-zoo's DQN hyperparameters (hyperparams/dqn.yml), for the SB3 side of the benchmarks.

No imports: sb3_peer.py's clock runs from its process's start, and this adds nothing to it.
"""

from __future__ import annotations

COLUMNS = (
    "n_timesteps",
    "learning_rate",
    "batch_size",
    "buffer_size",
    "learning_starts",
    "gamma",
    "target_update_interval",
    "train_freq",
    "gradient_steps",
    "exploration_fraction",
    "exploration_final_eps",
)
# Every entry: MlpPolicy, net_arch [256, 256]. One row per env, in COLUMNS' order.
# fmt: off
TABLE = {
    #                 steps    lr      batch  buffer   starts  gamma  target  freq  grad  fraction  final eps
    "CartPole-v1":    (50_000,  2.3e-3, 64,    100_000, 1000,   0.99,  10,     256,  128,  0.16,     0.04),
    "Acrobot-v1":     (100_000, 6.3e-4, 128,   50_000,  0,      0.99,  250,    4,    -1,   0.12,     0.1),
    "MountainCar-v0": (120_000, 4e-3,   128,   10_000,  1000,   0.98,  600,    16,   8,    0.2,      0.07),
    "LunarLander-v3": (100_000, 6.3e-4, 128,   50_000,  0,      0.99,  250,    4,    -1,   0.12,     0.1),  # the zoo's LunarLander-v2 entry
}
# fmt: on


def zoo(env_id: str) -> dict:
    """The zoo's settings for `env_id` as DQN's keyword arguments, n_timesteps first (not one of DQN's)."""
    return {**dict(zip(COLUMNS, TABLE[env_id], strict=True)), "policy_kwargs": dict(net_arch=[256, 256])}
