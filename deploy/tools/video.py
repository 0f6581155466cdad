"""An evaluation's video: frames from the env's rgb_array render or, where it
has none, the observation frames the network saw, scaled up and written to
MP4 (imageio-ffmpeg) or GIF (Pillow); needs the extra `video`."""

from __future__ import annotations

import math
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.envs import EnvFamily, family_of
from common.errors import RefusedInput
from common.files import UnsafeFile, refuse_unless_regular
from common.spaces import ObsSpec
from deploy.tools.policy import SavedPolicy

VIDEO_EXTRA = "pip install 'qfleet[video]'"


VIDEO_MIN_SIDE = 160  # observation frames are scaled up to at least this many pixels


class VideoError(RefusedInput):
    """A video that cannot be made here (a missing extra, an env with nothing to show)."""


def check_video_extra(path: Path) -> None:
    suffix = path.suffix.lower()
    if suffix not in (".mp4", ".gif"):
        raise VideoError(f"--video {path}: expected a .mp4 or .gif file name")
    if not path.parent.is_dir():
        raise VideoError(f"--video {path}: no directory {path.parent}")
    check_out(path)
    try:
        import imageio  # noqa: F401

        if suffix == ".mp4":
            import imageio_ffmpeg  # noqa: F401
        else:
            import PIL  # noqa: F401
    except ImportError as e:
        raise VideoError(f"--video needs {e.name}: {VIDEO_EXTRA}") from None


def check_out(path: Path) -> None:
    """VideoError (one line) unless `path` is a new path or a regular file: a
    device, a FIFO, a directory or a link is never written through or replaced."""
    try:
        refuse_unless_regular(path, "a video")
    except UnsafeFile as e:
        raise VideoError(str(e)) from None


def as_rgb(frame) -> np.ndarray:
    """An rgb_array render as (H, W, 3) uint8 (floats in [0, 1] scaled, grey and alpha handled)."""
    a = np.asarray(frame)
    if a.dtype != np.uint8:
        a = a.astype(np.float64)
        if a.size and a.max() <= 1.0:
            a = a * 255.0
        a = np.clip(np.rint(a), 0, 255).astype(np.uint8)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] not in (1, 3, 4):
        raise VideoError(f"a rendered frame of shape {a.shape} is not an image")
    if a.shape[2] == 1:
        a = np.repeat(a, 3, axis=2)
    return np.ascontiguousarray(a[:, :, :3])


# One colour per channel of a multi-channel map (MinAtar's): the highest channel set wins.
PALETTE = np.array(
    [
        [230, 25, 75],
        [60, 180, 75],
        [255, 225, 25],
        [0, 130, 200],
        [245, 130, 48],
        [145, 30, 180],
        [70, 240, 240],
        [240, 50, 230],
        [210, 245, 60],
        [250, 190, 212],
    ],
    np.uint8,
)


def observation_image(frame: np.ndarray, spec: ObsSpec) -> np.ndarray:
    """One stored frame (C, H, W) as an RGB picture, scaled up by whole pixels."""
    x = frame.astype(np.float32) * np.float32(spec.scale)  # uint8 pixels and bool maps -> [0, 1]
    if spec.dtype != "uint8":  # a float image: its own range
        lo, hi = float(x.min()), float(x.max())
        x = (x - lo) / (hi - lo) if hi > lo else np.zeros_like(x)
    c = x.shape[0]
    if c in (1, 3):
        rgb = np.clip(np.rint(x.transpose(1, 2, 0) * 255.0), 0, 255).astype(np.uint8)
        rgb = np.repeat(rgb, 3, axis=2) if c == 1 else rgb
    else:
        on = x > 0.5
        index = np.where(on.any(axis=0), c - 1 - np.argmax(on[::-1], axis=0), -1)
        rgb = np.zeros((*x.shape[1:], 3), np.uint8)
        rgb[index >= 0] = PALETTE[index[index >= 0] % len(PALETTE)]
    return scaled_up(rgb)


def scaled_up(rgb: np.ndarray) -> np.ndarray:
    """A small picture (MinAtar's 10x10, an observation frame) enlarged by whole
    pixels, nearest neighbour, to at least VIDEO_MIN_SIDE on its short side."""
    factor = max(1, math.ceil(VIDEO_MIN_SIDE / min(rgb.shape[:2])))
    return rgb if factor == 1 else np.repeat(np.repeat(rgb, factor, axis=0), factor, axis=1)


class VideoWriter:
    """Frames to an .mp4 (imageio-ffmpeg, H.264, streamed) or a .gif (Pillow,
    kept until close). Written to a temporary file beside the target and
    renamed at close(): a failed eval leaves no half video, and the target is
    replaced only if it is a regular file (or new)."""

    def __init__(self, path: Path, fps: float):
        import imageio.v2 as iio

        check_out(path)
        self.path, self.mp4 = path, path.suffix.lower() == ".mp4"
        # A GIF's frame delays are whole hundredths of a second: its fps is what they give.
        self.fps = float(fps) if self.mp4 else 100.0 / max(1, round(100.0 / fps))
        # The temporary made new (O_EXCL, no link followed, a random name), so the
        # writers below write our own file, never one planted under a name they could guess.
        self._tmp = path.with_name(f".{path.stem}.partial-{os.getpid()}-{secrets.token_hex(4)}{path.suffix}")
        os.close(os.open(self._tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644))
        try:
            if self.mp4:
                self._writer = iio.get_writer(
                    self._tmp,
                    format="FFMPEG",
                    mode="I",
                    fps=self.fps,
                    codec="libx264",
                    pixelformat="yuv420p",
                    macro_block_size=1,
                )
            else:
                self._writer = iio.get_writer(self._tmp, mode="I", duration=round(1000.0 / self.fps), loop=0)
        except BaseException:
            self._tmp.unlink(missing_ok=True)
            raise
        self.frames = 0
        self.size: tuple[int, int] | None = None  # (width, height)

    def add(self, rgb: np.ndarray) -> None:
        if self.mp4 and (rgb.shape[0] % 2 or rgb.shape[1] % 2):  # H.264 4:2:0 needs even sides
            rgb = np.pad(rgb, ((0, rgb.shape[0] % 2), (0, rgb.shape[1] % 2), (0, 0)), mode="edge")
        size = (rgb.shape[1], rgb.shape[0])
        if self.size is None:
            self.size = size
        elif size != self.size:
            raise VideoError(
                f"--video: the env rendered a {size[0]}x{size[1]} frame after {self.size[0]}x{self.size[1]} ones"
            )
        self._writer.append_data(rgb)
        self.frames += 1

    def close(self) -> None:
        self._writer.close()
        check_out(self.path)  # planted while it recorded: still refused (abort() removes the temporary)
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        try:
            self._writer.close()
        except Exception:  # noqa: BLE001 - already failing: the temporary file goes either way
            pass
        self._tmp.unlink(missing_ok=True)


@dataclass
class FrameSource:
    """Where a recorded episode's frames come from: "render" (the env's
    rgb_array, as its family renders copy 0) or "observation" (the frames the network saw)."""

    kind: str
    fps: float
    note: str = ""
    family: EnvFamily | None = None  # the env's, for "render"

    def frame(self, vec, raw, obs: ObsSpec) -> np.ndarray:
        if self.kind == "observation":
            return observation_image(obs.to_frames(raw[:1])[0], obs)
        assert self.family is not None  # a "render" source names the family that renders
        return scaled_up(as_rgb(self.family.render(vec)))


def frame_source(policy: SavedPolicy) -> FrameSource:
    """The env's rgb_array rendering where it works here, else (image envs)
    the observation frames; VideoError when neither is possible."""
    env, obs = policy.config.env, policy.obs
    family = family_of(env.id)
    # pygame renders off screen: no display needed, and SDL does not complain that there is none.
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    why = family.no_render
    if why is None:
        single = family.make_one(env.id, env.kwargs)
        modes = single.metadata.get("render_modes", [])
        fps = float(single.metadata.get("render_fps") or 30)
        single.close()
        if "rgb_array" not in modes:
            why = f"it has no rgb_array render mode (only {', '.join(modes) or 'none'})"
        else:
            try:
                probe = family.make_one(env.id, env.kwargs, "rgb_array")
                probe.reset(seed=0)
                as_rgb(probe.render())
                probe.close()
                return FrameSource("render", fps, "rendered by the env", family)
            except Exception as e:  # noqa: BLE001 - a missing renderer (pygame, seaborn) or a broken one
                why = f"its rgb_array rendering failed here ({type(e).__name__}: {str(e)[:120]})"
                if not obs.is_image:
                    raise VideoError(f"--video: env {env.id!r} cannot be recorded: {why}; {VIDEO_EXTRA}") from None
    if not obs.is_image:
        raise VideoError(f"--video: env {env.id!r} cannot be recorded: {why}, and its observations are not images")
    return FrameSource("observation", family.observation_fps, f"the observation frames the network saw: {why}")
