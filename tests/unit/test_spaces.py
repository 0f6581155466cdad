"""common/spaces.py: the observation spec made from an env's space, and what it refuses."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from common.spaces import SpaceError, obs_spec_of

Box = gym.spaces.Box


@pytest.mark.parametrize(
    "space, kind, frame_shape, dtype, layout, scale",
    [
        (Box(-1, 1, (4,), np.float32), "vector", (4,), "float32", "none", 1.0),
        (Box(-1, 1, (3, 5), np.float64), "vector", (15,), "float32", "none", 1.0),  # 2-D floats: flattened
        (Box(0, 10, (6,), np.int64), "vector", (6,), "float32", "none", 1.0),
        (Box(0, 255, (84, 84, 3), np.uint8), "image", (3, 84, 84), "uint8", "hwc", 1 / 255),
        (Box(0, 255, (1, 84, 84), np.uint8), "image", (1, 84, 84), "uint8", "chw", 1 / 255),
        (Box(0, 255, (210, 160), np.uint8), "image", (1, 210, 160), "uint8", "hw", 1 / 255),
        (Box(0, 1, (10, 10, 4), bool), "image", (4, 10, 10), "uint8", "hwc", 1.0),  # MinAtar
        (Box(0, 1, (10, 10, 7), bool), "image", (7, 10, 10), "uint8", "hwc", 1.0),  # more channels than colours
        (Box(0, 1, (3, 32, 32), np.float32), "image", (3, 32, 32), "float32", "chw", 1.0),  # a float image
    ],
)
def test_spec_of_each_kind_of_space(space, kind, frame_shape, dtype, layout, scale):
    spec = obs_spec_of(space)
    assert (spec.kind, spec.frame_shape, spec.dtype, spec.layout) == (kind, frame_shape, dtype, layout)
    assert spec.scale == pytest.approx(scale)
    sample = np.stack([space.sample() for _ in range(3)])
    frames = spec.to_frames(sample)
    assert frames.shape == (3, *frame_shape) and frames.dtype == np.dtype(dtype)


def test_hwc_frames_are_transposed_not_reshaped():
    image = np.arange(2 * 3 * 2, dtype=np.uint8).reshape(2, 3, 2)  # H=2, W=3, C=2
    spec = obs_spec_of(Box(0, 255, (2, 3, 2), np.uint8), image_layout="hwc")
    (frame,) = spec.to_frames(image[None])
    np.testing.assert_array_equal(frame[1], image[:, :, 1])  # channel 1 of the frame is channel 1 of the image


def test_stacks_multiply_channels():
    spec = obs_spec_of(Box(0, 255, (1, 84, 84), np.uint8), frame_stack=4)
    assert spec.obs_shape == (4, 84, 84) and spec.frame_nbytes == 84 * 84


def test_discrete_observations_are_one_hot():
    spec = obs_spec_of(gym.spaces.Discrete(5))
    assert spec.frame_shape == (5,) and spec.one_hot == 5
    np.testing.assert_array_equal(spec.to_frames(np.array([0, 3])), np.eye(5, dtype=np.float32)[[0, 3]])
    with pytest.raises(SpaceError, match="outside Discrete"):
        spec.to_frames(np.array([5]))


def test_an_ambiguous_image_needs_its_layout():
    with pytest.raises(SpaceError, match="env.image_layout"):
        obs_spec_of(Box(0, 255, (8, 8, 8), np.uint8))
    assert obs_spec_of(Box(0, 255, (8, 8, 8), np.uint8), image_layout="chw").frame_shape == (8, 8, 8)


@pytest.mark.parametrize(
    "space, says",
    [
        (gym.spaces.Dict({"a": Box(0, 1, (2,))}), "Dict"),
        (gym.spaces.Tuple((Box(0, 1, (2,)), gym.spaces.Discrete(2))), "Tuple"),
        (gym.spaces.Text(5), "Text"),
        (gym.spaces.MultiBinary(4), "MultiBinary"),
        (gym.spaces.MultiDiscrete([2, 3]), "MultiDiscrete"),
        (Box(0, 1, (2, 3, 4, 5), np.float32), "4 dimensions"),
        (Box(0, 1, (0,), np.float32), "empty"),
    ],
)
def test_spaces_qfleet_cannot_learn_are_refused_by_name(space, says):
    with pytest.raises(SpaceError) as refused:
        obs_spec_of(space, env_id="Some-v0")
    message = str(refused.value)
    assert says in message and "Some-v0" in message and "\n" not in message


def test_frame_stack_is_for_images_only():
    with pytest.raises(SpaceError, match="images only"):
        obs_spec_of(Box(-1, 1, (4,), np.float32), frame_stack=4)


def test_actions_that_are_not_discrete_are_refused_before_ray(tmp_path):
    from common.config import EnvConfig
    from common.envs import EnvError, inspect_env

    with pytest.raises(EnvError, match="not Discrete"):
        inspect_env(EnvConfig(id="MountainCarContinuous-v0"))


def test_a_missing_box2d_names_the_extra_that_installs_it():
    from common.envs.registry import _dependency_error

    hint = 'Box2D is not installed, you can install it by run `pip install swig` followed by `pip install "gymnasium[box2d]"`'
    error = _dependency_error("LunarLander-v3", gym.error.DependencyNotInstalled(hint))
    assert str(error) == "env 'LunarLander-v3' needs box2d: pip install 'qfleet[box2d]'"
    other = _dependency_error("Other-v0", gym.error.DependencyNotInstalled("something else"))
    assert "something else" in str(other)
