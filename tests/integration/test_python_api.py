"""The Python API (deploy/qfleet/, `import qfleet`) in one process: the
README's "From Python" block is this test's code, run as it is written;
and a config built in Python, tracked in W&B offline."""

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from tracking_servers import wandb_records

from deploy.rundir.layout import refuse_links
from deploy.tracking import flatten

ROOT = Path(__file__).resolve().parents[2]


def readme_python_block() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("## From Python", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readmes_python_block_trains_cartpole_acts_and_evaluates_100_episodes(tmp_path, monkeypatch, capsys):
    import gymnasium as gym

    import qfleet

    monkeypatch.chdir(tmp_path)  # the run lands in tmp_path/runs/
    names: dict = {}
    exec(compile(readme_python_block(), "README.md (From Python)", "exec"), names)  # no subprocess
    run, policy, action, evaluation = (names[k] for k in ("run", "policy", "action", "evaluation"))

    assert isinstance(run, qfleet.Run) and run.path.parent == tmp_path / "runs"
    summary = run.summary
    assert summary["status"] == "finished" and summary["solved"] and summary["stop_reason"] == "solved"
    assert summary["solve"]["confirmation"] is not None  # confirmed on fresh episodes, not a screening alone
    assert isinstance(action, int) and 0 <= action < 2
    assert isinstance(evaluation, qfleet.Evaluation) and len(evaluation.returns) == 100
    # The solve is the confirmation's 475 on 100 episodes; 100 fresh ones differ by their own noise (one CI run:
    # confirmed at 476.25, then 462.32 ± 79.05 fresh), so they are held to 425, six standard errors under 475.
    assert evaluation.mean >= 425, evaluation
    # The progress line and the final line of `qfleet train` were shown (quiet=False), and the print()s.
    err = capsys.readouterr()
    assert "CartPole-v1: solved in" in err.err and "Evaluation('CartPole-v1', 100 episodes" in err.out

    # The policy acts as its Q says, on one observation and on a batch, greedy or at an epsilon.
    env = gym.make("CartPole-v1")
    obs = np.stack([env.reset(seed=s)[0] for s in range(64)])
    q = policy.q_values(obs)
    assert q.shape == (64, 2) and np.array_equal(policy.act(obs), q.argmax(axis=1))
    assert policy.act(obs[0]) == int(q[0].argmax())
    assert set(np.unique(run.policy(seed=0).act(obs, epsilon=1.0))) == {0, 1}
    assert policy.version == summary["best_policy"]["policy_version"]
    # Evaluating the run on disk by its path gives the same episodes (each seeded by its index).
    again = qfleet.evaluate(str(run.path), episodes=100)
    assert np.array_equal(again.returns, evaluation.returns)
    # The metrics are metrics.jsonl's rows.
    rows = run.metrics()
    lines = (run.path / "metrics.jsonl").read_text().splitlines()
    assert len(rows) == len(lines) and rows[-1]["step"] <= summary["env_steps"] + 10**6
    assert run.metrics_frame().shape[0] == len(rows)


def test_refusals_are_exceptions_carrying_the_commands_line(tmp_path):
    import qfleet

    with pytest.raises(qfleet.ConfigError, match=r"learner\.lr: must be in \(0, 1\], got -1\.0"):
        qfleet.load_config(None, ["learner.lr=-1"])
    with pytest.raises(qfleet.RefusedInput, match="config file not found"):
        qfleet.train(tmp_path / "missing.toml")
    with pytest.raises(qfleet.RefusedInput, match="unknown section 'lerner'"):
        qfleet.train(overrides=["lerner.lr=0.1"], out=tmp_path / "never")
    assert not (tmp_path / "never").exists()  # refused before a run directory was made
    with pytest.raises(qfleet.RefusedInput, match="no such run directory"):
        qfleet.Run(tmp_path / "nope")
    with pytest.raises(qfleet.RefusedInput, match="--episodes must be >= 1"):
        qfleet.evaluate(Path(__file__).parents[1] / "data" / "run-d6ed1af", episodes=0)
    policy = qfleet.Run(Path(__file__).parents[1] / "data" / "run-d6ed1af").policy()
    with pytest.raises(qfleet.ObservationError, match=r"observations of shape \(3,\): this policy takes \(12,\)"):
        policy.act([1.0, 2.0, 3.0])


def test_a_config_built_in_python_trains_locally_with_its_overrides_tracked_in_wandb_offline(tmp_path, monkeypatch):
    """Also run.tracking = "wandb" (offline: no account here), its run file read back (one run, two checks:
    a tracked run's W&B side is the same from the CLI, which feeds the same RunMonitor)."""
    import qfleet

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    config = qfleet.load_config(ROOT / "deploy" / "configs" / "gridworld.toml", ["run.seed=3"])
    out = tmp_path / "grid"
    run = qfleet.train(config, overrides=["run.max_wall_s=60", "run.tracking=wandb"], out=out, local=True, quiet=True)
    assert run.config.run.seed == 3 and run.config.run.max_wall_s == 60
    assert run.summary["solved"]  # the grid world's exact Q*: q_error below its target, the greedy policy optimal
    assert run.summary["q_error"] < config.run.target_q_error

    (run_file,) = out.glob("wandb/offline-run-*/run-*.wandb")  # in the run directory, nowhere else
    records = wandb_records(run_file)
    kinds = [r.WhichOneof("record_type") for r in records]
    (wandb_run,) = [r.run for r in records if r.WhichOneof("record_type") == "run"]
    assert wandb_run.project == "qfleet" and wandb_run.display_name == "grid"
    params = {item.key: json.loads(item.value_json) for item in wandb_run.config.update if item.key != "_wandb"}
    assert params == flatten(json.loads((out / "config.json").read_text()))
    history = [r.history for r in records if r.WhichOneof("record_type") == "history"]
    rows = run.metrics()
    assert len(history) == len(rows)  # one W&B step per metrics.jsonl row
    steps = [json.loads(next(i.value_json for i in h.item if i.nested_key == ["env_steps"])) for h in history]
    assert steps == [row["step"] for row in rows]
    saved = {f.path for r in records if r.WhichOneof("record_type") == "files" for f in r.files.files}
    assert {"best-policy.msgpack", "summary.json", "config.json"} <= saved and "exit" in kinds
    # Copied, never linked: the run directory still holds no link (a resume would refuse one).
    refuse_links(out)
    assert all(os.stat(p).st_nlink == 1 for p in out.rglob("*") if p.is_file())
