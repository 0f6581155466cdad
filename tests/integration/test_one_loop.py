"""One loop for both runners (deploy/job/run.py): a Ray job and a --local one
write summary.json in one shape, and --local never imports Ray."""

import json
import subprocess
import sys
import textwrap
import time

from common.config import load
from deploy.job.local import run_local
from deploy.job.ray.launch import run_ray

# The grid world, stopped at a small step budget: both runners evaluate (its q_error is reported), neither solves.
TINY = ["run.max_env_steps=40000", "run.max_wall_s=90.0", "run.seed=5"]


# Mappings whose keys are data, not shape: a node's resources are what that machine has (a GPU, custom ones).
DATA_KEYED = {"resources"}


def key_paths(value, prefix=""):
    """Every key path of a JSON value, nested ones too ("collectors[].node_id"); values aside."""
    if isinstance(value, dict):
        paths = set()
        for key, inner in value.items():
            paths |= {f"{prefix}{key}"} | (set() if key in DATA_KEYED else key_paths(inner, f"{prefix}{key}."))
        return paths
    if isinstance(value, list):
        return set().union(set(), *(key_paths(item, f"{prefix[:-1]}[].") for item in value))
    return set()


def test_key_paths_see_nested_keys():
    assert key_paths({"a": [{"b": 1}, {"c": {"d": None}}], "e": 2}) == {"a", "a[].b", "a[].c", "a[].c.d", "e"}
    assert key_paths({"nodes": [{"resources": {"GPU": 1.0}}]}) == {"nodes", "nodes[].resources"}


def test_ray_and_local_runs_write_the_same_summary_keys(ray_local, tmp_path):
    config = load("deploy/configs/gridworld.toml", TINY)
    on_ray = run_ray(config, tmp_path / "ray", time.time())
    local = run_local(config, tmp_path / "local", time.time())
    for summary in (on_ray, local):
        assert summary["status"] == "finished" and summary["stop_reason"] == "max_env_steps", summary
        assert summary["q_error"] is not None and summary["best_policy"] is not None  # both evaluated
    written = [json.loads((tmp_path / name / "summary.json").read_text()) for name in ("ray", "local")]
    assert key_paths(written[0]) == key_paths(written[1]), key_paths(written[0]) ^ key_paths(written[1])
    assert {"collectors[].node_ip", "shards[].restarts", "learner.host", "placement.nodes[].node_ip"} <= key_paths(
        written[1]
    )
    assert local["learner"]["host"] == on_ray["learner"]["host"] == "driver"
    assert len(local["collectors"]) == config.actors.num_collectors and len(local["shards"]) == config.replay.num_shards


def test_a_local_run_never_imports_ray(tmp_path):
    """`qfleet train --local` from start to summary, in a process of its own: no ray module ever loaded."""
    seen, out = tmp_path / "modules.json", tmp_path / "run"
    argv = ["qfleet", "train", "deploy/configs/gridworld.toml", "--local", "--out", str(out)]
    argv += [f"--set={override}" for override in TINY]
    script = textwrap.dedent(
        f"""
        import atexit, json, runpy, sys
        atexit.register(lambda: open({str(seen)!r}, "w").write(json.dumps(sorted(sys.modules))))
        sys.argv = {argv!r}
        runpy.run_module("deploy.cli", run_name="__main__")
        """
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads((out / "summary.json").read_text())["status"] == "finished"
    modules = json.loads(seen.read_text())
    assert "deploy.job.local" in modules and "torch" in modules  # the run was this process's
    assert [m for m in modules if m == "ray" or m.startswith("ray.")] == []
