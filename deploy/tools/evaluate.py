"""`evaluate`: play a saved policy for N episodes side by side, each a function
of (policy, seed, index) alone, and summarise its returns; docs/evaluation.md
says how episodes are seeded, capped and recorded."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deploy.tools import liveline
from deploy.tools.liveline import LiveLine
from deploy.tools.policy import SavedPolicy
from deploy.tools.video import VideoWriter, frame_source

MAX_COPIES = 32  # env copies played side by side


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


def play(
    policy: SavedPolicy, net, vec, ids: list[int], seed: int, epsilon: float, cap: int, progress: Progress, record=None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Episodes `ids` side by side on vec's first len(ids) copies (any others
    play unseen), by the evaluator's player (actors/player.py); returns
    (returns, lengths, cut at the cap). Episode i is reset with seed + i and
    explores with its own generator: a function of (policy, seed, i) alone.
    record(vec, raw) is called after the reset and after every step of copy 0 while it runs."""
    from actors.observations import observation_view
    from actors.player import play as play_episodes
    from common.envs import env_seed, reset_copies

    n, copies = len(ids), vec.num_envs
    seeds = [env_seed(seed + ids[0] + k) for k in range(copies)]
    rngs = [np.random.default_rng([seed, i]) for i in ids] + [None] * (copies - n)
    raw = reset_copies(vec, policy.config.env, seeds)
    if record:
        record(vec, raw)

    def watch(raw, counted: np.ndarray, ended: np.ndarray, returns: np.ndarray) -> None:
        if record and counted[0]:
            record(vec, raw)
        progress.update(int(counted.sum()), returns[counted & ended].tolist())

    view = observation_view(policy.obs, copies, keep_frames=False)
    episodes = play_episodes(vec, view, net, raw, epsilon, rngs, cap, n, watch)
    progress.update(0, episodes.returns[episodes.capped].tolist())  # cut at the cap: finished here
    return episodes.returns, episodes.lengths, episodes.capped


@dataclass
class EvalResult:
    returns: np.ndarray
    lengths: np.ndarray
    capped: np.ndarray
    cap: int
    seconds: float
    epsilon: float  # what the episodes were played at
    video: dict | None = None

    def summary(self) -> dict:
        r = self.returns
        return {"mean": float(r.mean()), "std": float(r.std()), "min": float(r.min()), "max": float(r.max())}


def run_epsilon(policy: SavedPolicy) -> float:
    """The epsilon of the measure the policy's run is judged by (its config's
    run.eval_epsilon): what `qfleet eval` plays at unless told otherwise."""
    return policy.config.run.eval_epsilon


def evaluate(
    policy: SavedPolicy,
    episodes: int,
    epsilon: float,
    seed: int = 0,
    video: Path | None = None,
    video_episodes: int = 1,
    stream=None,
) -> EvalResult:
    """Play `episodes` episodes at `epsilon` (the first video_episodes of them
    recorded, one at a time, when video is set), each at most the env
    family's eval cap, the evaluator's. No default epsilon: a caller says
    greedy (0) or the run's own measure (run_epsilon) in so many words."""
    from common.envs import eval_step_cap, make_copies
    from common.nets import make_inference

    started = time.perf_counter()
    net = make_inference(policy.spec, policy.weights)
    cap = eval_step_cap(policy.config.env.id)
    progress = Progress(episodes, stream)
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    recorded = min(video_episodes, episodes) if video else 0
    video_info = None

    def run(vec, ids: list[int], record=None) -> None:
        parts.append(play(policy, net, vec, ids, seed, epsilon, cap, progress, record))

    try:
        if video is not None and recorded:
            video_info = _recorded(policy, video, recorded, run)
        rest = list(range(recorded, episodes))
        if rest:
            vec = make_copies(policy.config.env, min(MAX_COPIES, len(rest)))
            try:
                for start in range(0, len(rest), vec.num_envs):
                    run(vec, rest[start : start + vec.num_envs])
            finally:
                vec.close()
    finally:
        progress.close()
    returns, lengths, capped = (np.concatenate(column) for column in zip(*parts))
    return EvalResult(returns, lengths, capped, cap, time.perf_counter() - started, epsilon, video_info)


def _recorded(policy: SavedPolicy, video: Path, episodes: int, run) -> dict:
    """Episodes 0 .. episodes - 1 played one at a time on one copy by run(vec,
    [i], record), their frames written to `video`; what the video holds."""
    from common.envs import make_copies

    source = frame_source(policy)
    writer = VideoWriter(video, source.fps)
    try:
        vec = make_copies(policy.config.env, 1, "rgb_array" if source.kind == "render" else None)
        try:
            record = lambda v, raw: writer.add(source.frame(v, raw, policy.obs))
            for i in range(episodes):
                run(vec, [i], record)
        finally:
            vec.close()
        writer.close()
    except BaseException:
        writer.abort()
        raise
    assert writer.size is not None, "play() records each episode's first frame"
    width, height = writer.size
    return {
        "path": str(video),
        "episodes": episodes,
        "frames": writer.frames,
        "width": width,
        "height": height,
        "fps": writer.fps,
        "source": source.kind,
        "note": source.note,
    }
