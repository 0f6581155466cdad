"""`qfleet eval`: play a run's saved policy and report its returns, optionally
with a video (deploy/tools/evaluate.py plays; docs/evaluation.md explains)."""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

from common.errors import RefusedInput
from deploy.cli.saved_policy import BEST_POLICY, add_policy_arguments
from deploy.cli.spine import OK, declare, fail
from deploy.tools.evaluate import EvalResult, evaluate, run_epsilon
from deploy.tools.policy import SavedPolicy, load_policy
from deploy.tools.video import check_video_extra

HELP = "play a run's saved policy: mean return ± std, min, max (optionally a video)"
DESCRIPTION = (
    f"Play {BEST_POLICY} at the epsilon the run is judged by (its run.eval_epsilon; --epsilon: another) "
    "and report its returns over the episodes."
)

EPILOG = """\
examples:
  # 20 episodes at its run.eval_epsilon, seeds 0-19
  qfleet eval runs/CartPole-v1-20250101-120000
  # greedy, whatever the run's measure
  qfleet eval runs/breakout --episodes 100 --epsilon 0
  qfleet eval runs/four --episodes 100 --epsilon 0.05 --seed 7
  qfleet eval runs/four/checkpoint/learner-4096.msgpack --json
  qfleet eval runs/pong --episodes 3 --video pong.mp4 --video-episodes 3

--video needs the extra `video`: pip install 'qfleet[video]'
"""


def add_eval_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `eval` on the CLI's subparsers."""
    p = declare(subparsers, "eval", eval_main, HELP, DESCRIPTION, EPILOG)
    p.add_argument("--episodes", type=int, default=20, help="episodes to play (default 20)")
    p.add_argument(
        "--epsilon",
        type=float,
        default=None,
        help="probability of a uniformly random action (default: the run's run.eval_epsilon, the measure it is "
        "judged by; 0: greedy)",
    )
    p.add_argument("--seed", type=int, default=0, help="episode i starts from reset(seed=SEED + i) (default 0)")
    p.add_argument("--video", type=Path, metavar="FILE.mp4|FILE.gif", help="record the first episodes to this file")
    p.add_argument("--video-episodes", type=int, default=1, metavar="K", help="episodes the video shows (default 1)")
    p.add_argument("--json", action="store_true", help="print one JSON object with every episode's return and length")
    return add_policy_arguments(p, "play the latest checkpoint's network, not the run's best policy")


def _check_args(args: argparse.Namespace) -> str | None:
    if args.episodes < 1:
        return f"--episodes must be >= 1, got {args.episodes}"
    if args.epsilon is not None and not (0.0 <= args.epsilon <= 1.0):
        return f"--epsilon must be in [0, 1], got {args.epsilon}"
    if args.seed < 0:
        return f"--seed must be >= 0, got {args.seed}"
    if args.video_episodes < 1:
        return f"--video-episodes must be >= 1, got {args.video_episodes}"
    return None


def epsilon_source(args: argparse.Namespace) -> str:
    """Where the epsilon played came from: --epsilon, else the run's own measure."""
    return "--epsilon" if args.epsilon is not None else "run.eval_epsilon"


def describe(policy: SavedPolicy, result: EvalResult, args: argparse.Namespace) -> str:
    s = result.summary()
    n = len(result.returns)
    source = epsilon_source(args).replace("run.eval_epsilon", "the run's run.eval_epsilon")
    how = ("greedy" if result.epsilon == 0 else f"epsilon {result.epsilon:g}") + f" ({source})"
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
        return fail(problem, "eval")
    if args.video:
        # Gymnasium's checker warns about renders it finds odd (MinAtar's float64
        # frames), which the video converts anyway: nothing the user can act on.
        warnings.filterwarnings("ignore", category=UserWarning, module=r"gymnasium\.utils\.passive_env_checker")
    try:
        if args.video:
            check_video_extra(args.video)
        policy = load_policy(args.run, latest=args.latest)
        epsilon = args.epsilon if args.epsilon is not None else run_epsilon(policy)
        result = evaluate(policy, args.episodes, epsilon, args.seed, args.video, args.video_episodes)
    except RefusedInput as e:
        return fail(str(e), "eval")
    if args.json:
        print(
            json.dumps(
                {
                    "env_id": policy.config.env.id,
                    "checkpoint": str(policy.source),
                    "policy": policy.what,
                    "updates": policy.updates,
                    "episodes": len(result.returns),
                    "epsilon": result.epsilon,
                    "epsilon_from": epsilon_source(args),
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
    return OK
