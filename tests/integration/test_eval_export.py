"""After a real training run: `qfleet eval` solves CartPole-v1, its video decodes to the episode's frames, and
the ONNX and TorchScript exports, played in a process of their own, score exactly what `qfleet eval` scores.

Each trained run is made once per module (`qfleet train --local`: no Ray, reproducible with its seed), and
every command runs as its own process, as a user would run it.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deploy.rundir.layout import CONFIG_FILE

ROOT = Path(__file__).resolve().parents[2]
PIXELS_CONFIG = ROOT / "deploy" / "configs" / "gridworld-pixels.toml"


def qfleet(*argv, timeout=300) -> subprocess.CompletedProcess:
    out = subprocess.run(
        [sys.executable, "-m", "deploy.cli", *map(str, argv)],
        cwd=ROOT,
        capture_output=True,
        check=False,
        text=True,
        timeout=timeout,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return out


@pytest.fixture(scope="module")
def cartpole(tmp_path_factory) -> Path:
    """The default job (CartPole-v1, target 475) trained until solved."""
    run = tmp_path_factory.mktemp("cartpole") / "run"
    qfleet("train", "--local", "--out", run)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["solved"] and summary["config"]["run"]["target_return"] == 475.0
    return run


@pytest.fixture(scope="module")
def pixels(tmp_path_factory) -> Path:
    """The pixel grid world (a small CNN over 9x12 grey frames), trained briefly: a real image checkpoint."""
    run = tmp_path_factory.mktemp("pixels") / "run"
    qfleet("train", PIXELS_CONFIG, "--local", "--out", run, "--set", "run.max_env_steps=20000")
    assert (run / "checkpoint" / "run.msgpack").exists()
    return run


def eval_json(run: Path, *argv) -> dict:
    return json.loads(qfleet("eval", run, "--json", *argv).stdout)


# Played in a process of its own from the exported file alone: Gymnasium, NumPy and onnxruntime (or torch for
# TorchScript); episode i is a fresh gym.make reset with seed SEED + i, greedy over the model's q.
PLAYER = r"""
import json, sys
import gymnasium as gym
import numpy as np
spec = json.loads(sys.argv[1])
if spec["format"] == "onnx":
    import onnxruntime as ort
    session = ort.InferenceSession(spec["model"], providers=["CPUExecutionProvider"])
    q_of = lambda x: session.run(["q"], {"obs": x})[0]
else:
    import torch
    module = torch.jit.load(spec["model"])
    q_of = lambda x: module(torch.from_numpy(x)).detach().numpy()
if spec["env_id"].startswith("qfleet/"):
    gym.register(spec["env_id"], entry_point=spec["entry_point"], max_episode_steps=100)
returns = []
for i in range(spec["episodes"]):
    env = gym.make(spec["env_id"], **spec["kwargs"])
    obs, _ = env.reset(seed=spec["seed"] + i)
    total, done = 0.0, False
    while not done:
        x = np.asarray(obs, np.float32)
        x = x.transpose(2, 0, 1) if x.ndim == 3 else x  # the pixel world's HWC frame, channels first
        obs, reward, terminated, truncated, _ = env.step(int(np.argmax(q_of(x[None])[0])))
        total += reward
        done = terminated or truncated
    returns.append(total)
print(json.dumps({"returns": returns, "torch_imported": "torch" in sys.modules}))
"""


def play_exported(model: Path, fmt: str, run: Path, episodes: int, seed: int) -> dict:
    config = json.loads((run / CONFIG_FILE).read_text())
    spec = {
        "format": fmt,
        "model": str(model),
        "env_id": config["env"]["id"],
        "kwargs": config["env"]["kwargs"],
        "episodes": episodes,
        "seed": seed,
        "entry_point": "common.mdp.gridworld:GridWorldPixelsEnv",
    }
    out = subprocess.run(
        [sys.executable, "-c", PLAYER, json.dumps(spec)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_eval_of_the_trained_cartpole_balances_over_20_fresh_episodes(cartpole):
    out = qfleet("eval", cartpole, "--episodes", "20").stdout
    mean = float(
        re.search(r"20 episodes, greedy \(the run.s run.eval_epsilon\), seeds 0-19: return (-?[0-9.]+) ± ", out).group(
            1
        )
    )
    # Solved means confirmed at 475 on 100 other episodes; 20 fresh ones differ by their noise (about 18 a
    # standard error at a return's spread of 80), so they are held to 425.
    assert mean >= 425.0, out


def test_video_of_the_trained_cartpole_decodes_to_the_first_episode(cartpole, tmp_path):
    import imageio.v3 as iio

    got = eval_json(cartpole, "--episodes", "20", "--video", tmp_path / "out.mp4")
    frames = [frame for frame in iio.imiter(tmp_path / "out.mp4", plugin="FFMPEG")]
    assert len(frames) == got["lengths"][0] + 1 == got["video"]["frames"]  # the reset, then one per step
    assert all(frame.shape == (400, 600, 3) for frame in frames)
    assert got["lengths"][0] >= 400  # a trained pole, not a falling one
    meta = iio.immeta(tmp_path / "out.mp4", plugin="FFMPEG")
    assert meta["codec"] == "h264" and meta["fps"] == 50.0


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_exported_cartpole_scores_what_eval_scores_without_qfleet(cartpole, tmp_path, fmt):
    model = tmp_path / f"cartpole.{fmt}"
    qfleet("export", cartpole, "--format", fmt, "--out", model)
    want = eval_json(cartpole, "--episodes", "20", "--seed", "100")
    got = play_exported(model, fmt, cartpole, 20, seed=100)
    assert got["returns"] == want["returns"]
    assert np.mean(got["returns"]) == pytest.approx(want["mean"])
    assert got["torch_imported"] == (fmt == "torchscript")  # onnxruntime alone runs the ONNX model


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_exported_pixel_policy_scores_what_eval_scores(pixels, tmp_path, fmt):
    model = tmp_path / f"pixels.{fmt}"
    qfleet("export", pixels, "--format", fmt, "--out", model)
    want = eval_json(
        pixels, "--episodes", "10", "--seed", "3", "--video", tmp_path / "grid.gif", "--video-episodes", "2"
    )
    got = play_exported(model, fmt, pixels, 10, seed=3)
    assert got["returns"] == want["returns"]
    assert got["torch_imported"] == (fmt == "torchscript")
    assert want["video"]["frames"] == sum(want["lengths"][:2]) + 2 and want["video"]["source"] == "observation"
