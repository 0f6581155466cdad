"""`qfleet eval`: the saved network plays exactly the episodes a plain Gymnasium loop does, videos hold those
episodes' frames, and bad input is one line with exit status 2."""

from __future__ import annotations

import argparse
import io
import json
from collections import deque

import gymnasium as gym
import numpy as np
import pytest
import torch
from cli_runner import usage_error

from common.config import load
from common.envs import make_copies, register_qfleet_envs
from common.spaces import ObsSpec
from common.specs import env_info, net_spec
from deploy.cli.eval import add_eval_parser
from deploy.rundir import checkpoint
from deploy.rundir.checkpoint import RunState
from deploy.rundir.layout import CONFIG_FILE
from deploy.tools import evaluate as eval_cli
from deploy.tools import video
from deploy.tools.evaluate import Progress, evaluate
from deploy.tools.policy import load_policy
from learner.learner import Learner

PIXELS = ["env.id=qfleet/GridWorldPixels-v0", "learner.network=small_cnn", "learner.hidden=[32]"]


def make_run(path, overrides=(), seed=0):
    """A run directory as qfleet train leaves it (config.json, checkpoint/) with a freshly initialised learner."""
    config = load(None, list(overrides))
    spec = net_spec(config, env_info(config))
    learner = Learner(config.learner, spec, source=None, publisher=None, seed=seed)
    path.mkdir(parents=True, exist_ok=True)
    (path / CONFIG_FILE).write_text(json.dumps(config.to_dict()))
    progress = [{"env_steps": 0, "episodes": 0, "rng": ""}] * config.actors.num_collectors
    checkpoint.write(path, learner.state(), RunState(learner.updates, progress, 0.0, None))
    return config, learner.online.eval()


def reference_episode(config, module, seed, epsilon=0.0, rng=None, render=False):
    """One episode with a plain gym.make env, the torch module and the network input built by hand:
    vectors as float32, images channels first with the last frame_stack frames (zeros before the first)."""
    register_qfleet_envs()
    env = gym.make(config.env.id, render_mode="rgb_array" if render else None, **config.env.kwargs)
    obs, _ = env.reset(seed=seed)
    frames = [env.render()] if render else []
    image = np.asarray(obs).ndim == 3
    stack = (
        deque(
            [np.zeros_like(np.asarray(obs).transpose(2, 0, 1))] * config.env.frame_stack, maxlen=config.env.frame_stack
        )
        if image
        else None
    )
    total, length = 0.0, 0
    while True:
        if image:
            stack.append(np.asarray(obs).transpose(2, 0, 1))
            x = np.concatenate(stack)[None]
        else:
            x = np.asarray(obs, np.float32)[None]
        with torch.no_grad():
            action = int(module(torch.from_numpy(x)).argmax())
        if epsilon and rng.random() < epsilon:
            action = int(rng.integers(env.action_space.n))
        obs, reward, terminated, truncated, _ = env.step(action)
        total, length = total + reward, length + 1
        if render:
            frames.append(env.render())
        if terminated or truncated:
            return total, length, frames


def cli(*argv):
    parser = argparse.ArgumentParser()
    add_eval_parser(parser.add_subparsers())
    args = parser.parse_args(["eval", *map(str, argv)])
    return args.func(args)


def run_json(capsys, *argv):
    assert cli(*argv, "--json") == 0
    return json.loads(capsys.readouterr().out)


def test_greedy_returns_are_those_of_a_plain_gymnasium_loop_seeded_seed_plus_i(tmp_path, monkeypatch, capsys):
    config, module = make_run(tmp_path / "run", seed=4)
    monkeypatch.setattr(eval_cli, "MAX_COPIES", 3)  # 7 episodes: rounds of 3, 3 and 1 (2 copies unseen)
    got = run_json(capsys, tmp_path / "run", "--episodes", 7, "--seed", 11)
    want = [reference_episode(config, module, 11 + i)[:2] for i in range(7)]
    assert got["returns"] == [r for r, _ in want] and got["lengths"] == [n for _, n in want]
    assert len(set(got["returns"])) > 1  # the seeds matter: not seven copies of one episode
    assert got["mean"] == pytest.approx(np.mean(got["returns"])) and got["std"] == pytest.approx(np.std(got["returns"]))
    assert (got["min"], got["max"], got["updates"], got["capped"]) == (min(got["returns"]), max(got["returns"]), 0, 0)


def test_the_summary_line_shows_mean_std_min_max(tmp_path, capsys):
    make_run(tmp_path / "run")
    assert cli(tmp_path / "run", "--episodes", 4) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("CartPole-v1: ") and out[0].endswith("learner-0.msgpack (update 0)")
    assert (
        "4 episodes, greedy (the run's run.eval_epsilon), seeds 0-3: return " in out[1]
        and " ± " in out[1]
        and "  min " in out[1]
        and "  max " in out[1]
    )


def test_with_epsilon_each_episode_is_reproducible_alone(tmp_path):
    make_run(tmp_path / "run", seed=1)
    policy = load_policy(tmp_path / "run")
    full = evaluate(policy, 6, epsilon=0.3, seed=5)
    greedy = evaluate(policy, 6, epsilon=0.0, seed=5)
    assert not np.array_equal(full.returns, greedy.returns)  # the exploration changed some episodes
    from common.nets import make_inference

    net = make_inference(policy.spec, policy.weights)
    vec = make_copies(policy.config.env, 1)
    alone, _, _ = eval_cli.play(policy, net, vec, [4], 5, 0.3, 500, Progress(1, io.StringIO()))
    assert alone[0] == full.returns[4]


def test_eval_plays_at_the_runs_own_eval_epsilon_unless_told_and_says_which(tmp_path, capsys):
    make_run(tmp_path / "run", ["run.eval_epsilon=0.3"], seed=1)
    policy = load_policy(tmp_path / "run")
    got = run_json(capsys, tmp_path / "run", "--episodes", 6, "--seed", 5)
    assert (got["epsilon"], got["epsilon_from"]) == (0.3, "run.eval_epsilon")
    assert got["returns"] == evaluate(policy, 6, 0.3, seed=5).returns.tolist()
    greedy = run_json(capsys, tmp_path / "run", "--episodes", 6, "--seed", 5, "--epsilon", 0)
    assert (greedy["epsilon"], greedy["epsilon_from"]) == (0.0, "--epsilon")
    assert greedy["returns"] == evaluate(policy, 6, 0.0, seed=5).returns.tolist() != got["returns"]
    assert cli(tmp_path / "run", "--episodes", 2) == 0
    assert "2 episodes, epsilon 0.3 (the run's run.eval_epsilon), seeds 0-1: return " in capsys.readouterr().out
    assert cli(tmp_path / "run", "--episodes", 2, "--epsilon", 0.05) == 0
    assert "2 episodes, epsilon 0.05 (--epsilon), seeds 0-1: return " in capsys.readouterr().out


def test_pixel_policy_sees_channels_first_frame_stacks(tmp_path, capsys):
    config, module = make_run(
        tmp_path / "run", [*PIXELS, "env.frame_stack=2", "env.kwargs={exploring_starts = true}"], seed=2
    )
    got = run_json(capsys, tmp_path / "run", "--episodes", 5, "--seed", 3)
    want = [reference_episode(config, module, 3 + i)[:2] for i in range(5)]
    assert got["returns"] == [r for r, _ in want] and got["lengths"] == [n for _, n in want]


@pytest.mark.parametrize("suffix", ["mp4", "gif"])
def test_video_holds_every_frame_of_the_recorded_episodes(tmp_path, capsys, suffix):
    import imageio.v3 as iio

    config, module = make_run(tmp_path / "run", seed=3)
    out = tmp_path / f"play.{suffix}"
    got = run_json(capsys, tmp_path / "run", "--episodes", 4, "--video", out, "--video-episodes", 2)
    if suffix == "mp4":
        frames = np.stack(list(iio.imiter(out, plugin="FFMPEG")))
    else:  # Pillow shows a frame identical to the one before as the earlier one, for longer: expand it
        shown = list(iio.imiter(out, plugin="pillow"))
        repeats = [round(iio.immeta(out, index=i, plugin="pillow")["duration"] / 20) for i in range(len(shown))]
        frames = np.stack([f for f, n in zip(shown, repeats) for _ in range(n)])
    lengths = got["lengths"][:2]
    assert len(frames) == sum(lengths) + 2 == got["video"]["frames"]  # a frame after each reset and each step
    assert frames.shape[1:3] == (400, 600)
    assert got["video"] | {"path": None} == {
        "path": None,
        "episodes": 2,
        "frames": len(frames),
        "width": 600,
        "height": 400,
        "fps": 50.0,
        "source": "render",
        "note": "rendered by the env",
    }
    # The frames are those episodes' own: the reference loop renders the same pictures.
    _, _, first = reference_episode(config, module, 0, render=True)
    _, _, second = reference_episode(config, module, 1, render=True)
    want = np.stack(first + second).astype(np.float32)
    assert np.abs(frames[..., :3].astype(np.float32) - want).mean() < 3.0  # lossy H.264 / a GIF palette
    assert got["returns"] == [reference_episode(config, module, i)[0] for i in range(4)]  # recording changes nothing
    assert not list(tmp_path.glob(".*partial*"))


def test_a_pixel_env_without_rgb_array_records_its_observation_frames(tmp_path, capsys):
    import imageio.v3 as iio

    make_run(tmp_path / "run", PIXELS)
    out = tmp_path / "grid.gif"
    got = run_json(capsys, tmp_path / "run", "--episodes", 1, "--video", out)
    frames = np.stack(list(iio.imiter(out, plugin="pillow")))
    durations = [iio.immeta(out, index=i, plugin="pillow")["duration"] for i in range(len(frames))]
    assert sum(durations) / 40 == got["lengths"][0] + 1 == got["video"]["frames"]  # 25 fps
    assert got["video"]["source"] == "observation" and "no rgb_array render mode" in got["video"]["note"]
    factor = 18  # the 9x12 picture scaled by whole pixels to at least 160 on its short side
    assert frames.shape[1:3] == (9 * factor, 12 * factor)


def test_observation_image_colours_each_channel_of_a_map():
    grey = video.observation_image(
        np.array([[[0, 255], [128, 64]]], np.uint8), ObsSpec("image", (1, 2, 2), "uint8", scale=1 / 255)
    )
    assert grey.shape == (160, 160, 3) and tuple(grey[0, 0]) == (0, 0, 0) and tuple(grey[0, 159]) == (255, 255, 255)
    maps = np.zeros((4, 2, 2), np.uint8)
    maps[0, 0, 0] = maps[3, 0, 0] = 1  # two channels set: the higher one's colour
    maps[1, 1, 1] = 1
    pic = video.observation_image(maps, ObsSpec("image", (4, 2, 2), "uint8", scale=1.0))
    assert tuple(pic[0, 0]) == tuple(video.PALETTE[3]) and tuple(pic[159, 159]) == tuple(video.PALETTE[1])
    assert tuple(pic[0, 159]) == (0, 0, 0)


def test_progress_is_one_live_line_on_a_terminal():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    now = [0.0]
    stream = Tty()
    p = Progress(10, stream, clock=lambda: now[0])
    p.update(5, [])
    assert stream.getvalue() == ""  # nothing in the first second
    now[0] = 1.5
    p.update(5, [1.0, 3.0])
    now[0] = 1.6
    p.update(5, [2.0])  # within the refresh period: not redrawn
    assert (
        stream.getvalue().count("\r\x1b[2K") == 1
        and "episodes      2 / 10" in stream.getvalue()
        and "2.00" in stream.getvalue()
    )
    p.close()
    assert stream.getvalue().endswith("\r\x1b[2K") and "\n" not in stream.getvalue()
    quiet = io.StringIO()
    q = Progress(10, quiet, clock=lambda: now[0] + 100)
    q.update(5, [1.0])
    q.close()
    assert quiet.getvalue() == ""  # not a terminal: no progress line


# ---------------------------------------------------------------- bad input: one line, exit 2


def one_line_error(capsys, *argv) -> str:
    return usage_error(capsys, cli, "eval", *argv)


def test_no_checkpoint(tmp_path, capsys):
    assert "no such file" in one_line_error(capsys, tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    assert CONFIG_FILE in one_line_error(capsys, tmp_path / "empty")
    config = load(None)
    (tmp_path / "fresh").mkdir()
    (tmp_path / "fresh" / CONFIG_FILE).write_text(json.dumps(config.to_dict()))
    assert "no checkpoint here" in one_line_error(capsys, tmp_path / "fresh")
    (tmp_path / "notes.txt").write_text("hello")
    assert "not a run directory or a checkpoint file" in one_line_error(capsys, tmp_path / "notes.txt")


@pytest.mark.parametrize("damage", ["truncate", "garbage", "other_kind"])
def test_a_corrupted_learner_file_is_refused_by_name(tmp_path, capsys, damage):
    from common import wire

    make_run(tmp_path / "run")
    (learner_file,) = (tmp_path / "run" / "checkpoint").glob("learner-*.msgpack")
    data = learner_file.read_bytes()
    learner_file.write_bytes(
        {"truncate": data[: len(data) // 2], "garbage": b"\x93" * 50, "other_kind": wire.encode("weights", {"x": 1})}[
            damage
        ]
    )
    assert str(learner_file) in one_line_error(capsys, tmp_path / "run")
    assert str(learner_file) in one_line_error(capsys, learner_file)


def test_weights_of_another_network_are_refused(tmp_path, capsys):
    make_run(tmp_path / "small", ["learner.hidden=[8, 8]"])
    make_run(tmp_path / "run")
    (small,) = (tmp_path / "small" / "checkpoint").glob("learner-*.msgpack")
    target = tmp_path / "run" / "checkpoint" / "learner-0.msgpack"
    target.write_bytes(small.read_bytes())
    err = one_line_error(capsys, tmp_path / "run")
    assert f"{target}: weights.trunk.0.weight: expected shape (128, 4), got (8, 4)" in err


def test_bad_options(tmp_path, capsys):
    make_run(tmp_path / "run")
    assert "--episodes must be >= 1" in one_line_error(capsys, tmp_path / "run", "--episodes", 0)
    assert "--epsilon must be in [0, 1]" in one_line_error(capsys, tmp_path / "run", "--epsilon", 1.5)
    assert "--seed must be >= 0" in one_line_error(capsys, tmp_path / "run", "--seed", -1)
    assert "expected a .mp4 or .gif" in one_line_error(capsys, tmp_path / "run", "--video", tmp_path / "x.avi")
    assert "no directory" in one_line_error(capsys, tmp_path / "run", "--video", tmp_path / "no" / "x.mp4")


@pytest.mark.parametrize("module", ["imageio", "imageio_ffmpeg"])
def test_a_missing_video_extra_is_named(tmp_path, capsys, monkeypatch, module):
    import sys

    make_run(tmp_path / "run")
    monkeypatch.setitem(sys.modules, module, None)  # import fails as if not installed
    err = one_line_error(capsys, tmp_path / "run", "--video", tmp_path / "x.mp4")
    assert f"--video needs {module}: pip install 'qfleet[video]'" in err
    assert not (tmp_path / "x.mp4").exists()


def test_an_env_with_nothing_to_show_is_refused_before_playing(tmp_path, capsys):
    make_run(tmp_path / "run", ["env.id=qfleet/GridWorld-v0"])
    err = one_line_error(capsys, tmp_path / "run", "--video", tmp_path / "x.mp4")
    assert "cannot be recorded" in err and "not images" in err
    assert not list(tmp_path.glob("*.mp4")) and not list(tmp_path.glob(".*partial*"))


def test_atari_records_the_preprocessed_frames_of_its_vector_env(tmp_path, capsys):
    import imageio.v3 as iio

    make_run(tmp_path / "run", ["env.id=ALE/Pong-v5", "env.frame_stack=4", "learner.hidden=[32]"])
    got = run_json(capsys, tmp_path / "run", "--episodes", 1, "--video", tmp_path / "pong.mp4")
    frames = list(iio.imiter(tmp_path / "pong.mp4", plugin="FFMPEG"))
    assert len(frames) == got["lengths"][0] + 1 and got["lengths"][0] > 500  # a whole game (21 points), not a life
    assert frames[0].shape == (168, 168, 3)  # the 84x84 grey frame the network saw, twice the size
    assert got["video"]["source"] == "observation" and "AtariVectorEnv does not render" in got["video"]["note"]


def test_a_run_dir_plays_its_best_policy_and_latest_its_checkpoint(tmp_path, capsys):
    """The best policy (another network than the checkpoint's) is what a RUN_DIR plays by default."""
    from common import wire
    from common.nets.torch_module import weights_of
    from deploy.rundir import best_policy

    config, checkpointed = make_run(tmp_path / "run", seed=2)
    spec = net_spec(config, env_info(config))
    other = Learner(config.learner, spec, source=None, publisher=None, seed=9).online.eval()
    record = {
        "policy_version": 77,
        "confirmed": True,
        "screening": {"mean_return": 480.0},
        "confirmation": {"mean_return": 490.0},
    }
    best_policy.write(tmp_path / "run", wire.encode_weights(77, weights_of(other)), record)
    best = run_json(capsys, tmp_path / "run", "--episodes", 3, "--seed", 5)
    assert best["policy"] == "best policy (confirmed)" and best["updates"] == 77
    assert best["returns"] == [reference_episode(config, other, 5 + i)[0] for i in range(3)]
    latest = run_json(capsys, tmp_path / "run", "--episodes", 3, "--seed", 5, "--latest")
    assert latest["policy"] == "latest checkpoint" and latest["updates"] == 0
    assert latest["returns"] == [reference_episode(config, checkpointed, 5 + i)[0] for i in range(3)]
    explicit = run_json(capsys, tmp_path / "run" / "checkpoint", "--episodes", 1)  # a checkpoint asked for by name
    assert explicit["policy"] == "latest checkpoint"


def test_a_corrupt_best_policy_is_one_line_exit_2(tmp_path, capsys):
    from deploy.rundir import best_policy

    make_run(tmp_path / "run")
    (tmp_path / "run" / best_policy.FILE).write_bytes(b"\x00" * 40)
    assert cli(tmp_path / "run") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and best_policy.FILE in err[0]


def test_a_minatar_video_is_enlarged_to_160_pixels_and_records_without_warnings(tmp_path, capfd):
    """MinAtar renders 10x10 float64 frames: the video scales them up by whole pixels (nearest
    neighbour) and Gymnasium's checker says nothing about them."""
    import imageio.v3 as iio

    overrides = ["env.id=MinAtar/Breakout-v1", "learner.network=small_cnn", "learner.hidden=[16]"]
    make_run(tmp_path / "run", overrides)
    out = tmp_path / "breakout.mp4"
    assert cli(tmp_path / "run", "--episodes", 1, "--video", out) == 0
    captured = capfd.readouterr()
    assert "WARN" not in captured.err and "Warning" not in captured.err, captured.err
    assert "rendered by the env" in captured.out
    frames = np.stack(list(iio.imiter(out, plugin="FFMPEG")))
    assert min(frames.shape[1:3]) >= 160
    # Whole pixels: each 16x16 block of the first frame is one colour (H.264 blurs edges a little).
    block = frames[0, 16:32, 16:32].astype(int)
    assert np.abs(block - block[8, 8]).max() <= 24


def test_a_folder_of_runs_or_a_sweep_is_named_as_such_not_as_a_broken_run(tmp_path, capsys):
    for name in ("A", "B", "C", "D"):
        (tmp_path / "runs" / name).mkdir(parents=True)
        (tmp_path / "runs" / name / CONFIG_FILE).write_text("{}")
    (tmp_path / "runs" / "notes").mkdir()  # holds no run: not counted
    runs = tmp_path / "runs"
    assert one_line_error(capsys, runs) == (
        f"qfleet eval: {runs}: a folder of 4 runs, not a run; give one of them: {runs / 'A'}, {runs / 'B'}, {runs / 'C'}, ...\n"
    )
    sweep = tmp_path / "sweep"
    (sweep / "trial_x_00000" / "run").mkdir(parents=True)
    (sweep / "trial_x_00000" / "run" / "metrics.jsonl").write_text("")
    (sweep / "sweep.json").write_text("{}")
    err = one_line_error(capsys, sweep)
    assert (
        err
        == f"qfleet eval: {sweep}: a sweep's directory (1 run of its trials), not a run; give one of them: {sweep / 'trial_x_00000' / 'run'}\n"
    )
