"""A `--local` run is reproducible: the same run.seed gives the same learner updates and evaluation returns to
the bit, a different seed does not (the README's promise, held; Tianshou keeps test_dqn_determinism beside its DQN).

The budget is env steps (run.max_env_steps), never wall time, and evaluations come every run.local_eval_every
updates: nothing a run decides hangs on the clock. What the clock does set (progress rows, checkpoint times,
wall_s) is left out of the comparison."""

from __future__ import annotations

import json
from pathlib import Path

from deploy.cli.main import main

# Two collectors into two prioritized shards with 3-step returns: the paths where an order or an RNG could slip.
TINY = [
    "actors.num_collectors=2",
    "actors.envs_per_collector=4",
    "actors.chunk_size=128",
    "actors.n_step=3",
    "replay.num_shards=2",
    "replay.capacity=5000",
    "replay.min_size=256",
    "replay.rate_tolerance=4096",
    "learner.batch_size=32",
    "learner.hidden=[32]",
    "learner.target_period=20",
    "run.max_env_steps=3000",
    "run.max_wall_s=100000",
    "run.checkpoint_period_s=100000",
    "run.local_eval_every=25",
    "run.eval_episodes=2",
    "run.confirm_episodes=0",
    "run.stop_on_target=false",
]


def _train(out: Path, seed: int) -> dict:
    sets = [arg for value in [*TINY, f"run.seed={seed}"] for arg in ("--set", value)]
    assert main(["train", "deploy/configs/cartpole.toml", "--local", "--out", str(out), *sets]) == 0
    summary = json.loads((out / "summary.json").read_text())
    (learner_file,) = (out / "checkpoint").glob("learner-*.msgpack")
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return {
        # The learner's whole state: online and target weights, the optimizer's moments, its update count.
        "learner": learner_file.read_bytes(),
        "best_policy": (out / "best-policy.msgpack").read_bytes(),
        # Every evaluation, at the env step it was logged at (its wall time left out).
        "evals": [{k: v for k, v in row.items() if k != "time"} for row in rows if "charts/eval_return" in row],
        "counts": {k: summary[k] for k in ("env_steps", "learner_updates", "final_eval_return", "best_eval_return")},
        "shards": summary["shards"],
    }


def test_the_same_seed_gives_the_same_run_to_the_bit_and_another_seed_another(tmp_path, capsys):
    first = _train(tmp_path / "a", seed=1)
    other = _train(tmp_path / "b", seed=2)
    again = _train(tmp_path / "c", seed=1)  # after another run in this process: no global state leaks across
    assert first["counts"]["learner_updates"] > 100 and len(first["evals"]) >= 5, first["counts"]
    assert first["counts"]["env_steps"] >= 3000
    for key in first:
        assert again[key] == first[key], key
    assert other["learner"] != first["learner"]
    assert other["evals"] != first["evals"]
