"""Atari through AtariVectorEnv: qfleet's own frame stacking gives the network exactly what ale-py's would.

qfleet steps AtariVectorEnv with single frames (stack_num = 1) and stacks
them itself, so replay can store each frame once. On the same seeds and
actions, across episode ends (short episodes: 100 agent steps), its stacks
must equal those of AtariVectorEnv(stack_num = 4), frame for frame.
"""

from __future__ import annotations

import numpy as np
import pytest
from ale_py.vector_env import AtariVectorEnv

from actors.observations import FrameStacker
from common.config import EnvConfig
from common.envs import inspect_env, make_vec
from common.envs.atari import game_of, sticky_default

KWARGS = {"max_num_frames_per_episode": 400, "repeat_action_probability": 0.0, "noop_max": 30}


def test_qfleet_stacks_match_ale_pys_own_frame_for_frame():
    env = EnvConfig(id="ALE/Pong-v5", frame_stack=4, kwargs=KWARGS)
    ours = make_vec(env, 3)
    spec = inspect_env(env).obs
    theirs = AtariVectorEnv("pong", 3, stack_num=4, reward_clipping=False, num_threads=1, **KWARGS)
    view = FrameStacker(spec, 3)
    raw, _ = ours.reset(seed=11)
    stacked, _ = theirs.reset(seed=11)
    view.reset(raw)
    rng = np.random.default_rng(0)
    restart = np.zeros(3, bool)
    ends = 0
    for _ in range(330):
        np.testing.assert_array_equal(view.net_input(), stacked)
        action = rng.integers(0, 6, 3)
        raw, r1, term1, trunc1, _ = ours.step(action)
        stacked, r2, term2, trunc2, _ = theirs.step(action)
        np.testing.assert_array_equal(r1, r2)  # the game's own score: qfleet clips (if asked) in the collector
        np.testing.assert_array_equal(term1 | trunc1, term2 | trunc2)
        view.step(raw, restart)
        restart = term1 | trunc1
        ends += int(restart.sum())
    assert ends >= 6  # several episode ends, on every copy


def test_ids_and_defaults():
    assert game_of("ALE/SpaceInvaders-v5") == "space_invaders" and game_of("PongNoFrameskip-v4") == "pong"
    assert sticky_default("ALE/Pong-v5") == 0.25 and sticky_default("PongNoFrameskip-v4") == 0.0
    info = inspect_env(EnvConfig(id="ALE/Breakout-v5", frame_stack=4))
    assert info.obs.obs_shape == (4, 84, 84) and info.obs.dtype == "uint8" and info.num_actions == 4


def steps_to_first_end(vec, seed: int = 3) -> int:
    vec.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for t in range(1, 5000):
        _, _, term, trunc, _ = vec.step(rng.integers(0, 4, 1))
        if term[0] or trunc[0]:
            return t
    return 5000


def test_a_lost_life_ends_a_training_episode_but_not_an_evaluation():
    env = EnvConfig(id="ALE/Breakout-v5", kwargs={"episodic_life": True, "repeat_action_probability": 0.0})
    training, evaluation = steps_to_first_end(make_vec(env, 1)), steps_to_first_end(make_vec(env, 1, evaluation=True))
    assert training < evaluation  # Breakout has 5 lives: the whole game lasts longer than its first life


def test_frames_are_stacked_by_qfleet_not_by_the_env():
    with pytest.raises(Exception, match="frame_stack"):
        make_vec(EnvConfig(id="ALE/Pong-v5", kwargs={"stack_num": 4}), 1)


def test_an_unknown_atari_game_is_one_line_and_exit_2(tmp_path):
    import subprocess
    import sys

    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "train",
            "deploy/configs/pong.toml",
            "--set",
            "env.id=ALE/NoSuchGame-v5",
            "--local",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "ALE/NoSuchGame-v5" in lines[0] and "Traceback" not in proc.stderr, proc.stderr
