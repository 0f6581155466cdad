"""Time to target on Acrobot-v1, MountainCar-v0 and LunarLander-v3: qfleet's configs against SB3, side by side.

    python tests/bench/envs_bench.py [--envs acrobot mountaincar lunarlander] [--seeds 0 1 2]

The criterion of each env (its config's run.target_return), both sides
alike: a greedy screening evaluation over 20 episodes whose mean return
reaches the target (-100, -110, 200), confirmed by a mean at the target over
100 fresh episodes of the same policy. For each env and each seed, in turn:
`qfleet train deploy/configs/ENV.toml --set run.seed=SEED` as its own
process (timed from the command's start, Ray start-up included, to the end
of the solving confirmation), then Stable-Baselines3's DQN with
rl-baselines3-zoo's hyperparameters for that env (hyperparams/dqn.yml; the
zoo tunes LunarLander-v2, run here on v3) as its own process: screened
every EVAL_EVERY env steps on its own env (20 episodes, deterministic),
timed from its process's start (imports included) to the solving
confirmation, evaluation time not counted, with tests/bench/sb3_peer.py's
SolveClock, as for CartPole. SB3 trains for the zoo's
n_timesteps, and an unsolved run goes on with the final epsilon up to
SB3_MAX_FACTOR times that; qfleet stops at its config's budget. An unsolved
run counts as slower than any solved one in the medians.

Writes docs/bench-results/envs.json: per env the runs, both medians and
their ratio (qfleet / SB3, lower is better). The run for one SB3 seed is
also `python tests/bench/envs_bench.py --sb3 Acrobot-v1 --seed 0` (one JSON line).
"""

from __future__ import annotations

import time

START = time.time()  # the SB3 side's clock starts before its imports, as qfleet's starts before its own

import argparse
import json
import os
import sys
import tempfile
from functools import partial
from pathlib import Path

from zoo import zoo

HERE = Path(__file__).parent
CONFIGS = HERE.parents[1] / "deploy" / "configs"

ENVS = {
    "acrobot": ("Acrobot-v1", "acrobot.toml"),
    "mountaincar": ("MountainCar-v0", "mountaincar.toml"),
    "lunarlander": ("LunarLander-v3", "lunarlander.toml"),
}
ZOO = {env_id: zoo(env_id) for env_id, _ in ENVS.values()}  # rl-baselines3-zoo's settings (tests/bench/zoo.py)
EVAL_EVERY = {"Acrobot-v1": 2_500, "MountainCar-v0": 2_500, "LunarLander-v3": 5_000}
EVAL_EPISODES = 20
SB3_MAX_FACTOR = 2


def target_of(config_file: str) -> float:
    from common.config import load

    return load(CONFIGS / config_file).run.target_return


# ---------------------------------------------------------------- the SB3 side (its own process)


def sb3_main(env_id: str, seed: int, target: float) -> None:
    import gymnasium as gym
    from sb3_peer import SolveClock  # qfleet's criterion: a screening at the target, confirmed on 100 fresh episodes
    from stable_baselines3 import DQN

    settings = dict(ZOO[env_id])
    n_timesteps = settings.pop("n_timesteps")
    model = DQN("MlpPolicy", gym.make(env_id), seed=seed, device="cpu", verbose=0, **settings)
    clock = SolveClock(gym.make(env_id), seed, target, EVAL_EVERY[env_id], START)
    model.learn(n_timesteps, callback=clock)
    while clock.time_to_solve_s is None and model.num_timesteps < SB3_MAX_FACTOR * n_timesteps:
        model.learn(n_timesteps // 4, callback=clock, reset_num_timesteps=False)
    print(
        json.dumps(
            {
                "seed": seed,
                "solved": clock.time_to_solve_s is not None,
                "time_to_solve_s": clock.time_to_solve_s,
                "env_steps": model.num_timesteps,
                "updates": model._n_updates,
                "eval_s": round(clock.eval_s, 2),
                "best_eval_return": max((m for _, m in clock.evals), default=None),
                "evals": clock.evals,
                "confirmations": clock.confirmations,
                "wall_s": round(time.time() - START, 2),
            }
        )
    )


def sb3_run(env_id: str, seed: int, target: float) -> dict:
    from common_bench import last_json_line

    load = os.getloadavg()[0]
    result = last_json_line([sys.executable, __file__, "--sb3", env_id, "--seed", str(seed), "--target", str(target)])
    return {**result, "load_before": round(load, 2), "load_after": round(os.getloadavg()[0], 2)}


# ---------------------------------------------------------------- qfleet's side


def qfleet_run(config_file: str, seed: int) -> dict:
    from common_bench import job_figures, run_job

    load = os.getloadavg()[0]  # this machine is shared: what else ran is part of the figure
    with tempfile.TemporaryDirectory() as tmp:
        began = time.time()
        summary, _ = run_job(Path(tmp), [f"run.seed={seed}"], config=str(CONFIGS / config_file))
    return {
        **job_figures(seed, summary, "best_eval_return"),
        "wall_s": round(time.time() - began, 2),
        "load_before": round(load, 2),
        "load_after": round(os.getloadavg()[0], 2),
    }


def wait_for(lock: Path | None) -> None:
    """Runs share the cores with nothing else of ours: wait while another benchmark holds its lock."""
    while lock is not None and lock.exists():
        time.sleep(30)


def main() -> None:
    from common_bench import median_time, ratio, save, side_by_side

    parser = argparse.ArgumentParser()
    parser.add_argument("--envs", nargs="+", choices=sorted(ENVS), default=list(ENVS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument(
        "--wait-for",
        type=Path,
        metavar="FILE",
        help="before each run, wait while FILE exists (another benchmark's lock)",
    )
    parser.add_argument("--sb3", metavar="ENV_ID", help="run one SB3 seed of ENV_ID (the subprocess of this bench)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--target", type=float)
    args = parser.parse_args()
    if args.sb3:
        sb3_main(args.sb3, args.seed, args.target)
        return
    path = HERE.parents[1] / "docs" / "bench-results" / "envs.json"
    results = json.loads(path.read_text()).get("envs", {}) if path.exists() else {}
    for name in args.envs:
        env_id, config_file = ENVS[name]
        target = target_of(config_file)
        qfleet, sb3 = side_by_side(
            args.seeds,
            partial(qfleet_run, config_file),
            "sb3",
            partial(sb3_run, env_id, target=target),
            label=(name,),
            before_each=partial(wait_for, args.wait_for),
        )
        q, s = median_time(qfleet), median_time(sb3)
        results[env_id] = {
            "date": time.strftime("%Y-%m-%d %H:%M"),
            "config": f"deploy/configs/{config_file}",
            "criterion": f"greedy eval mean >= {target:g} over {EVAL_EPISODES} episodes, confirmed over 100 fresh episodes",
            "seeds": args.seeds,
            "qfleet_runs": qfleet,
            "sb3_runs": sb3,
            "sb3_settings": ZOO[env_id],
            "sb3_eval_every": EVAL_EVERY[env_id],
            "qfleet_median_s": q,
            "sb3_median_s": s,
            "ratio": ratio(q, s),
        }
        print(f"{env_id}: qfleet median {q} s, SB3 median {s} s, ratio {results[env_id]['ratio']}", flush=True)
        save("envs", {"envs": results})  # after each env: a long bench keeps what it measured


if __name__ == "__main__":
    main()
