"""`qfleet eval`: play a saved policy and report its returns; optionally record a video.

    qfleet eval RUN_DIR|CHECKPOINT_FILE [--episodes N] [--epsilon E] [--seed S]
                [--video FILE.mp4|FILE.gif] [--video-episodes K] [--json] [--latest]

What is played from a RUN_DIR is the run's best policy
(RUN_DIR/best-policy.msgpack, deploy/rundir/best_policy.py: the version whose
confirming evaluation reached the target, else the best-scoring one
evaluated), or with --latest, or where a run has none, the online network
of its latest checkpoint (RUN_DIR/checkpoint/, deploy/rundir/checkpoint.py); both
are checked msgpack, never unpickled, played on the env of the run's
config.json. CHECKPOINT_FILE may be RUN_DIR/checkpoint/, its run.msgpack,
or one learner-N.msgpack in it; the config is the run directory's either way.

The network sees exactly what training fed it: each raw observation goes
through the run's ObsSpec (`to_frames`) and the evaluator's observation view
(actors/observations.py: vectors as they are, images as the last
`env.frame_stack` frames, channels first, zeros before an episode's first),
and the same inference (NumPy for an MLP, one-thread torch for a conv net).

Episode i is a function of (policy, --seed S, i) alone, so any episode can be
replayed by itself (the ONNX and TorchScript tests do so): its env copy is
reset with seed S + i (modulo 2**31 - 2**20, common.envs.env_seed) and, with
--epsilon > 0, its exploration draws come from its own generator
(numpy default_rng([S, i])). Episodes are played side by side, up to 32 env
copies at a time: one gym.make per copy in a SyncVectorEnv (Atari ids: one
AtariVectorEnv, whose copies ale-py seeds S + i too, playing whole games).
An episode is cut at the evaluator's cap (10,000 steps, or 27,000 for Atari)
if the env's own time limit is longer or missing; the summary says how many were.

--video records the first K episodes (--video-episodes, default 1), one
after another, to an MP4 (H.264 through imageio-ffmpeg, frames padded to an
even width and height) or a GIF (Pillow): one frame after the reset and one
after every step, so an episode of L steps gives L + 1 frames (a GIF shows a frame
identical to the one before as that one, for twice as long: Pillow merges them). Frames come
from Gymnasium's render_mode="rgb_array" where the env has it (CartPole,
Acrobot, MountainCar, LunarLander: pygame; MinAtar with seaborn, whose 10x10
frames are scaled up by whole pixels to 160, as every frame under 160 px). Where it has none (Atari through
ale-py's AtariVectorEnv, the pixel grid world, MinAtar without seaborn) an
image env's video shows the observation frames the network saw (the newest
frame of each stack: grey, RGB, or one colour per channel for MinAtar's
maps), scaled up by whole pixels to at least 160 on the short side. It needs
the optional extra `video` (pip install 'qfleet[video]').

The summary: mean return ± its standard deviation (over episodes, ddof 0),
min and max, the mean episode length; --json prints one object with every
episode's return and length instead. On a terminal an eval that takes over a
second shows one live progress line (stderr).

Exit status: 0; 2 for bad input (no checkpoint, a corrupted one, an env that
cannot be made, a missing extra), with one line `qfleet eval: ...`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common import wire
from common.atari import is_atari
from common.config import Config, EnvConfig
from common.errors import RefusedInput
from common.nets import NetSpec, WeightsError, check_weights
from common.spaces import ObsSpec
from deploy.rundir import best_policy, checkpoint
from deploy.rundir.checkpoint import CheckpointError
from deploy.rundir.layout import CONFIG_FILE
from deploy.tools import liveline
from deploy.tools.liveline import LiveLine

MAX_COPIES = 32  # env copies played side by side
VIDEO_EXTRA = "pip install 'qfleet[video]'"
VIDEO_MIN_SIDE = 160  # observation frames are scaled up to at least this many pixels

EPILOG = """\
examples:
  qfleet eval runs/CartPole-v1-20250101-120000                 # 20 greedy episodes, seeds 0-19
  qfleet eval runs/CartPole-v1-20250101-120000 --episodes 100 --epsilon 0.05 --seed 7
  qfleet eval runs/four/checkpoint/learner-4096.msgpack --json
  qfleet eval runs/pong --episodes 3 --video pong.mp4 --video-episodes 3

--video needs the extra `video`: pip install 'qfleet[video]'
"""


class VideoError(RefusedInput):
    """A video that cannot be made here (a missing extra, an env with nothing to show)."""


# ---------------------------------------------------------------- the saved policy


@dataclass
class SavedPolicy:
    """The online network of a checkpoint, and the run it belongs to."""

    run_dir: Path
    source: Path  # the learner file read
    config: Config
    obs: ObsSpec
    spec: NetSpec
    weights: dict[str, np.ndarray]
    updates: int
    what: str = "latest checkpoint"  # or "best policy (confirmed)", "best policy (not confirmed)"


def _resolve(path: Path) -> tuple[Path, Path | None]:
    """(run directory, the learner file asked for or None for the latest)."""
    if path.is_dir():
        if (path / CONFIG_FILE).exists() or not (path / "run.msgpack").exists():
            return path, None
        return path.parent, None  # RUN_DIR/checkpoint/
    if not path.exists():
        raise CheckpointError(f"{path}: no such file or directory")
    if path.name == "run.msgpack":
        return path.parent.parent, None
    if checkpoint.LEARNER_FILE.fullmatch(path.name):
        return path.parent.parent, path
    raise CheckpointError(f"{path}: not a run directory or a checkpoint file (run.msgpack, learner-N.msgpack)")


def load_policy(path: str | Path, latest: bool = False) -> SavedPolicy:
    """The run's config, env spaces, network and saved online weights: those
    of the run's best policy (deploy/rundir/best_policy.py) where it has one, unless
    `latest` or a checkpoint file is asked for; else its latest checkpoint's.
    CheckpointError (or EnvError) in one line for anything that does not fit."""
    from common.specs import env_info, net_spec

    run_dir, learner_file = _resolve(Path(path))
    config = checkpoint.read_config(run_dir)
    checkpoint_asked = learner_file is not None or Path(path).resolve() != run_dir.resolve()  # checkpoint/, run.msgpack
    if not (latest or checkpoint_asked) and best_policy.path_of(run_dir).exists():
        return _load_best(run_dir, config)
    if learner_file is None:
        state, _ = checkpoint.read(run_dir, config.actors.num_collectors)
    else:
        state = checkpoint.read_file(learner_file)
    info = env_info(config)
    spec = net_spec(config, info)
    try:
        body = wire.decode(state, checkpoint.LEARNER_KIND)
        updates = wire.require(body, "updates", int, checkpoint.LEARNER_KIND)
        if learner_file is None:  # the one run.msgpack names: checkpoint.write names it by its update count
            learner_file = checkpoint.checkpoint_dir(run_dir) / f"learner-{updates}.msgpack"
        online = wire.require(body, "online", dict, checkpoint.LEARNER_KIND)
        for name, value in online.items():
            wire.check_weight_array(f"{checkpoint.LEARNER_KIND}.online.{name}", value)
        check_weights(spec, online)
    except (wire.WireError, WeightsError) as e:
        raise CheckpointError(f"{learner_file or checkpoint.checkpoint_dir(run_dir)}: {e}") from None
    return SavedPolicy(run_dir, learner_file, config, info.obs, spec, online, updates)


def _load_best(run_dir: Path, config: Config) -> SavedPolicy:
    from common.specs import env_info, net_spec

    path = best_policy.path_of(run_dir)
    try:
        record, online = best_policy.read(run_dir)
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read ({e})") from None
    info = env_info(config)
    spec = net_spec(config, info)
    try:
        check_weights(spec, online)
    except WeightsError as e:
        raise CheckpointError(f"{path}: {e}") from None
    what = f"best policy ({'confirmed' if record['confirmed'] else 'not confirmed'})"
    return SavedPolicy(run_dir, path, config, info.obs, spec, online, record["policy_version"], what)


# ---------------------------------------------------------------- env copies


def make_copies(env: EnvConfig, num: int, render_mode: str | None = None):
    """`num` copies of the run's env stepped together, next-step autoreset.

    Not common.envs.make_vec's native vector env: CartPole's draws every
    copy's start from one generator, and an eval's episode must be
    reproducible alone (copy k is seeded by its own seed). Atari ids are
    ale-py's AtariVectorEnv either way (its preprocessing is the env)."""
    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    from common.envs import make_one, make_vec

    if is_atari(env.id):
        return make_vec(env, num, evaluation=True)
    made = [make_one(env.id, env.kwargs, render_mode) for _ in range(num)]  # EnvError here: one line
    return SyncVectorEnv([lambda e=e: e for e in made], autoreset_mode=AutoresetMode.NEXT_STEP)


def reset_copies(vec, env: EnvConfig, seeds: list[int]):
    """Reset copy k with seeds[k] (consecutive: ale-py seeds copy k with seeds[0] + k)."""
    if is_atari(env.id):
        return vec.reset(seed=seeds[0])[0]
    return vec.reset(seed=list(seeds))[0]


# ---------------------------------------------------------------- video


def _check_video_extra(path: Path) -> None:
    suffix = path.suffix.lower()
    if suffix not in (".mp4", ".gif"):
        raise VideoError(f"--video {path}: expected a .mp4 or .gif file name")
    if not path.parent.is_dir():
        raise VideoError(f"--video {path}: no directory {path.parent}")
    try:
        import imageio  # noqa: F401

        if suffix == ".mp4":
            import imageio_ffmpeg  # noqa: F401
        else:
            import PIL  # noqa: F401
    except ImportError as e:
        raise VideoError(f"--video needs {e.name}: {VIDEO_EXTRA}") from None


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
    renamed at close(): a failed eval leaves no half video."""

    def __init__(self, path: Path, fps: float):
        import imageio.v2 as iio

        self.path, self.mp4 = path, path.suffix.lower() == ".mp4"
        # A GIF's frame delays are whole hundredths of a second: its fps is what they give.
        self.fps = float(fps) if self.mp4 else 100.0 / max(1, round(100.0 / fps))
        self._tmp = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")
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
    rgb_array) or "observation" (the frames the network saw)."""

    kind: str
    fps: float
    note: str = ""

    def frame(self, vec, raw, obs: ObsSpec) -> np.ndarray:
        if self.kind == "render":
            return scaled_up(as_rgb(vec.envs[0].render()))
        return observation_image(obs.to_frames(raw[:1])[0], obs)


def frame_source(policy: SavedPolicy) -> FrameSource:
    """The env's rgb_array rendering where it works here, else (image envs)
    the observation frames; VideoError when neither is possible."""
    from common.envs import make_one

    env, obs = policy.config.env, policy.obs
    # pygame renders off screen: no display needed, and SDL does not complain that there is none.
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    why = "ale-py's AtariVectorEnv does not render"
    if not is_atari(env.id):
        single = make_one(env.id, env.kwargs)
        modes = single.metadata.get("render_modes", [])
        fps = float(single.metadata.get("render_fps") or 30)
        single.close()
        if "rgb_array" not in modes:
            why = f"it has no rgb_array render mode (only {', '.join(modes) or 'none'})"
        else:
            try:
                probe = make_one(env.id, env.kwargs, "rgb_array")
                probe.reset(seed=0)
                as_rgb(probe.render())
                probe.close()
                return FrameSource("render", fps, "rendered by the env")
            except Exception as e:  # noqa: BLE001 - a missing renderer (pygame, seaborn) or a broken one
                why = f"its rgb_array rendering failed here ({type(e).__name__}: {str(e)[:120]})"
                if not obs.is_image:
                    raise VideoError(f"--video: env {env.id!r} cannot be recorded: {why}; {VIDEO_EXTRA}") from None
    if not obs.is_image:
        raise VideoError(f"--video: env {env.id!r} cannot be recorded: {why}, and its observations are not images")
    fps = 15.0 if is_atari(env.id) else 25.0  # Atari: 60 Hz, 4 frames skipped
    return FrameSource("observation", fps, f"the observation frames the network saw: {why}")


# ---------------------------------------------------------------- playing


@dataclass
class Progress:
    """One live line on a terminal (stderr) once an eval takes over a second."""

    total: int
    stream: object = None  # None: sys.stderr
    clock: object = time.monotonic
    done: int = 0
    steps: int = 0
    returns: list = field(default_factory=list)

    def __post_init__(self):
        self._line = LiveLine(self.stream, self.clock, liveline.AFTER_S, liveline.PERIOD_S)

    def update(self, steps: int, finished: list[float]) -> None:
        self.steps += steps
        self.done += len(finished)
        self.returns.extend(finished)
        now = self._line.due()
        if now is not None:
            mean = f"{np.mean(self.returns):9.2f}" if self.returns else "        -"
            self._line.show(
                f"[{now - self._line.start:6.1f}s] eval  episodes {self.done:>6,} / {self.total:,}  "
                f"mean return {mean}  steps {self.steps:>10,}",
                now,
            )

    def close(self) -> None:
        self._line.close()


def greedy_actions(q: np.ndarray, epsilon: float, rngs: list, running: np.ndarray) -> np.ndarray:
    """argmax Q, each running copy's action replaced with probability epsilon
    by a uniform one drawn from that episode's own generator."""
    action = q.argmax(axis=1)
    if epsilon > 0:
        for k in np.flatnonzero(running):
            if rngs[k].random() < epsilon:
                action[k] = rngs[k].integers(q.shape[1])
    return action


def play(
    policy: SavedPolicy, net, vec, ids: list[int], seed: int, epsilon: float, cap: int, progress: Progress, record=None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Episodes `ids` side by side on vec's first len(ids) copies (any others
    play unseen); returns (returns, lengths, cut at the cap). record(vec, raw)
    is called after the reset and after every step of copy 0 while it runs."""
    from actors.observations import observation_view
    from common.envs import env_seed

    n, copies = len(ids), vec.num_envs
    seeds = [env_seed(seed + ids[0] + k) for k in range(copies)]
    rngs = [np.random.default_rng([seed, i]) for i in ids] + [None] * (copies - n)
    view = observation_view(policy.obs, copies, keep_frames=False)
    raw = reset_copies(vec, policy.config.env, seeds)
    view.reset(raw)
    if record:
        record(vec, raw)
    returns, lengths = np.zeros(copies), np.zeros(copies, np.int64)
    running = np.arange(copies) < n
    ended = np.zeros(copies, dtype=bool)
    for _ in range(cap):
        action = greedy_actions(net(view.net_input()), epsilon, rngs, running)
        raw, reward, terminated, truncated, _ = vec.step(action)
        view.step(raw, ended)
        ended = terminated | truncated
        returns += np.where(running, reward, 0.0)  # the env's own reward, as the evaluator reports
        lengths += running
        if record and running[0]:
            record(vec, raw)
        finished = running & ended
        running &= ~ended
        progress.update(int((running | finished).sum()), returns[finished].tolist())
        if not running.any():
            break
    progress.update(0, returns[running].tolist())  # cut at the cap: finished here
    return returns[:n], lengths[:n], running[:n].copy()


@dataclass
class EvalResult:
    returns: np.ndarray
    lengths: np.ndarray
    capped: np.ndarray
    cap: int
    seconds: float
    video: dict | None = None

    def summary(self) -> dict:
        r = self.returns
        return {"mean": float(r.mean()), "std": float(r.std()), "min": float(r.min()), "max": float(r.max())}


def evaluate(
    policy: SavedPolicy,
    episodes: int,
    epsilon: float = 0.0,
    seed: int = 0,
    video: Path | None = None,
    video_episodes: int = 1,
    stream=None,
) -> EvalResult:
    """Play `episodes` episodes (the first video_episodes of them recorded, one at a time, when video is set)."""
    from common.nets import make_inference

    started = time.perf_counter()
    net = make_inference(policy.spec, policy.weights)
    from actors.evaluator import eval_step_cap  # the evaluator's own cap on an episode

    cap = eval_step_cap(policy.config.env.id)
    env = policy.config.env
    progress = Progress(episodes, stream)
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    recorded = min(video_episodes, episodes) if video else 0
    video_info = None
    try:
        if recorded:
            source = frame_source(policy)
            writer = VideoWriter(video, source.fps)
            try:
                vec = make_copies(env, 1, "rgb_array" if source.kind == "render" else None)
                try:
                    record = lambda v, raw: writer.add(source.frame(v, raw, policy.obs))
                    for i in range(recorded):
                        parts.append(play(policy, net, vec, [i], seed, epsilon, cap, progress, record))
                finally:
                    vec.close()
                writer.close()
            except BaseException:
                writer.abort()
                raise
            width, height = writer.size
            video_info = {
                "path": str(video),
                "episodes": recorded,
                "frames": writer.frames,
                "width": width,
                "height": height,
                "fps": writer.fps,
                "source": source.kind,
                "note": source.note,
            }
        rest = list(range(recorded, episodes))
        if rest:
            vec = make_copies(env, min(MAX_COPIES, len(rest)))
            try:
                for start in range(0, len(rest), vec.num_envs):
                    parts.append(
                        play(policy, net, vec, rest[start : start + vec.num_envs], seed, epsilon, cap, progress)
                    )
            finally:
                vec.close()
    finally:
        progress.close()
    returns, lengths, capped = (np.concatenate(column) for column in zip(*parts))
    return EvalResult(returns, lengths, capped, cap, time.perf_counter() - started, video_info)


# ---------------------------------------------------------------- the command


def add_eval_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `eval` on the CLI's subparsers; its func is `eval_main`."""
    p = subparsers.add_parser(
        "eval",
        help="play a run's saved policy: mean return ± std, min, max (optionally a video)",
        description="Play a run's best policy (the confirmed one, else the best-scoring one evaluated; "
        "--latest: its latest checkpoint) greedily (or epsilon-greedily) "
        "and report its returns over the episodes.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run", metavar="RUN_DIR|CHECKPOINT_FILE", help="a run directory, its checkpoint/, or a file in it")
    p.add_argument("--episodes", type=int, default=20, help="episodes to play (default 20)")
    p.add_argument(
        "--epsilon", type=float, default=0.0, help="probability of a uniformly random action (default 0: greedy)"
    )
    p.add_argument("--seed", type=int, default=0, help="episode i starts from reset(seed=SEED + i) (default 0)")
    p.add_argument("--video", type=Path, metavar="FILE.mp4|FILE.gif", help="record the first episodes to this file")
    p.add_argument("--video-episodes", type=int, default=1, metavar="K", help="episodes the video shows (default 1)")
    p.add_argument("--json", action="store_true", help="print one JSON object with every episode's return and length")
    p.add_argument(
        "--latest", action="store_true", help="play the latest checkpoint's network, not the run's best policy"
    )
    p.set_defaults(func=eval_main)
    return p


def _fail(message: str) -> int:
    print(f"qfleet eval: {message}", file=sys.stderr)
    return 2


def _check_args(args: argparse.Namespace) -> str | None:
    if args.episodes < 1:
        return f"--episodes must be >= 1, got {args.episodes}"
    if not (0.0 <= args.epsilon <= 1.0):
        return f"--epsilon must be in [0, 1], got {args.epsilon}"
    if args.seed < 0:
        return f"--seed must be >= 0, got {args.seed}"
    if args.video_episodes < 1:
        return f"--video-episodes must be >= 1, got {args.video_episodes}"
    return None


def describe(policy: SavedPolicy, result: EvalResult, args: argparse.Namespace) -> str:
    s = result.summary()
    n = len(result.returns)
    how = "greedy" if args.epsilon == 0 else f"epsilon {args.epsilon:g}"
    seeds = f"seed {args.seed}" if n == 1 else f"seeds {args.seed}-{args.seed + n - 1}"
    lines = [
        f"{policy.config.env.id}: {policy.what}, {policy.source} (update {policy.updates:,})",
        f"{n} episode{'s' if n > 1 else ''}, {how}, {seeds}: return {s['mean']:.2f} ± {s['std']:.2f}  min {s['min']:.2f}  "
        f"max {s['max']:.2f}  length {result.lengths.mean():.1f}  ({result.seconds:.1f}s)",
    ]
    if result.capped.any():
        lines.append(f"{int(result.capped.sum())} episodes cut at the eval's cap of {result.cap:,} steps")
    if result.video:
        v = result.video
        lines.append(
            f"video: {v['path']} ({v['episodes']} episode{'s' if v['episodes'] > 1 else ''}, {v['frames']:,} frames, "
            f"{v['width']}x{v['height']}, {v['fps']:g} fps; {v['note']})"
        )
    return "\n".join(lines)


def eval_main(args: argparse.Namespace) -> int:
    problem = _check_args(args)
    if problem:
        return _fail(problem)
    if args.video:
        # Gymnasium's checker warns about renders it finds odd (MinAtar's float64
        # frames), which the video converts anyway: nothing the user can act on.
        warnings.filterwarnings("ignore", category=UserWarning, module=r"gymnasium\.utils\.passive_env_checker")
    try:
        if args.video:
            _check_video_extra(args.video)
        policy = load_policy(args.run, latest=args.latest)
        result = evaluate(policy, args.episodes, args.epsilon, args.seed, args.video, args.video_episodes)
    except RefusedInput as e:
        return _fail(str(e))
    if args.json:
        print(
            json.dumps(
                {
                    "env_id": policy.config.env.id,
                    "checkpoint": str(policy.source),
                    "policy": policy.what,
                    "updates": policy.updates,
                    "episodes": len(result.returns),
                    "epsilon": args.epsilon,
                    "seed": args.seed,
                    **result.summary(),
                    "mean_length": float(result.lengths.mean()),
                    "returns": result.returns.tolist(),
                    "lengths": result.lengths.tolist(),
                    "capped": int(result.capped.sum()),
                    "eval_s": result.seconds,
                    "video": result.video,
                }
            )
        )
    else:
        print(describe(policy, result, args))
    return 0
