"""`ObsSpec`: what one observation is, from the env's space to the network's input. More: docs/modules.md."""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from common.errors import RefusedInput


class SpaceError(RefusedInput):
    """An observation space qfleet cannot learn from; the message names it."""


@dataclass(frozen=True)
class ObsSpec:
    kind: str  # "vector" or "image"
    frame_shape: tuple[int, ...]  # one stored frame: (D,) for a vector, (C, H, W) for an image
    dtype: str  # how frames are stored: "float32" or "uint8"
    stack: int = 1  # frames per observation (images)
    layout: str = "none"  # the env's image layout: "hwc", "chw" or "hw"; "none" for vectors
    one_hot: int = 0  # Discrete(n) observations: n
    scale: float = 1.0  # what the network multiplies the stored values by

    @property
    def is_image(self) -> bool:
        return self.kind == "image"

    @property
    def obs_shape(self) -> tuple[int, ...]:
        """One observation as the network sees it: (D,), or (stack * C, H, W)."""
        if not self.is_image:
            return self.frame_shape
        c, h, w = self.frame_shape
        return (self.stack * c, h, w)

    @property
    def frame_nbytes(self) -> int:
        return math.prod(self.frame_shape) * np.dtype(self.dtype).itemsize

    def to_frames(self, raw) -> np.ndarray:
        """A batch of raw env observations (E, ...) as stored frames (E, *frame_shape)."""
        if self.one_hot:
            index = np.asarray(raw, dtype=np.int64).reshape(-1)
            if index.min(initial=0) < 0 or index.max(initial=0) >= self.one_hot:
                raise SpaceError(f"observation index outside Discrete({self.one_hot})")
            out = np.zeros((len(index), self.one_hot), np.float32)
            out[np.arange(len(index)), index] = 1.0
            return out
        x = np.asarray(raw)
        if self.layout == "hwc":
            x = x.transpose(0, 3, 1, 2)
        elif self.layout == "hw":
            x = x[:, None]
        elif not self.is_image:
            x = x.reshape(len(x), -1)
        return np.ascontiguousarray(x, dtype=self.dtype)


def obs_spec_of(space: gym.Space, frame_stack: int = 1, image_layout: str = "auto", env_id: str = "env") -> ObsSpec:
    """The ObsSpec of an env's (single) observation space; SpaceError names what cannot be learned."""
    where = f"env {env_id!r}: observation space {space}"
    if frame_stack < 1:
        raise SpaceError(f"{where}: env.frame_stack must be >= 1, got {frame_stack}")
    if isinstance(space, gym.spaces.Discrete):
        if frame_stack != 1:
            raise SpaceError(f"{where}: env.frame_stack applies to images only")
        return ObsSpec("vector", (int(space.n),), "float32", one_hot=int(space.n))
    if not isinstance(space, gym.spaces.Box):
        raise SpaceError(f"{where} is not a Box (vector or image) or Discrete: qfleet cannot learn from it")
    shape, dtype = tuple(space.shape), np.dtype(space.dtype)
    if not shape or math.prod(shape) == 0:
        raise SpaceError(f"{where}: an empty observation")
    pixels = dtype == np.uint8 or dtype == np.bool_
    if not pixels and not np.issubdtype(dtype, np.number):
        raise SpaceError(f"{where}: dtype {dtype} is not numeric")
    if len(shape) == 3 or (len(shape) == 2 and pixels):
        layout = _layout(shape, image_layout, where)
        if len(shape) == 2:  # layout "hw"
            c, (h, w) = 1, shape
        elif layout == "hwc":
            c, h, w = shape[2], shape[0], shape[1]
        else:  # "chw"
            c, h, w = shape
        stored = "uint8" if pixels else "float32"
        scale = 1.0 / 255.0 if dtype == np.uint8 else 1.0
        return ObsSpec("image", (int(c), int(h), int(w)), stored, stack=frame_stack, layout=layout, scale=scale)
    if len(shape) > 2:
        raise SpaceError(f"{where}: {len(shape)} dimensions (expected a vector, or an image of 2 or 3)")
    if frame_stack != 1:
        raise SpaceError(f"{where}: env.frame_stack applies to images only")
    return ObsSpec("vector", (math.prod(shape),), "float32")


def _layout(shape: tuple[int, ...], asked: str, where: str) -> str:
    if len(shape) == 2:
        return "hw"
    if asked in ("hwc", "chw"):
        return asked
    if asked != "auto":
        raise SpaceError(f"{where}: env.image_layout must be 'auto', 'hwc' or 'chw', got {asked!r}")
    # The channel axis is the short one: MinAtar (10, 10, 4) and Gymnasium's
    # Atari (210, 160, 3) are HWC, ale-py's vector env (1, 84, 84) is CHW.
    if shape[2] < min(shape[0], shape[1]):
        return "hwc"
    if shape[0] < min(shape[1], shape[2]):
        return "chw"
    raise SpaceError(f"{where}: cannot tell its channel axis; set env.image_layout to 'hwc' or 'chw'")
