"""`qfleet`: train, resume and plan from the command line.

    qfleet train [CONFIG] [--set key=value]... [--out DIR] [--local] [--address ADDR]
    qfleet resume RUN_DIR [--address ADDR]
    qfleet plan gridworld [--gamma G] [--noise N] [--living-reward R] [--method value|policy] [--json]

Exit status: 0 when the run finished (solved or at its budget), 2 for bad
input (config, env id), 1 for a failure during the run.
"""

from __future__ import annotations

import time

START_TIME = time.time()  # before the heavy imports: times count from the command's start

import argparse
import sys
from datetime import datetime
from pathlib import Path

from common.config import ConfigError, load
from common.envs import EnvError

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "cartpole.toml"


def _fail(message: str) -> int:
    print(f"qfleet: {message}", file=sys.stderr)
    return 2


def _default_out(config) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{config.env.id.replace('/', '_')}-{stamp}"


def _run_ray_job(config, out: Path, address: str | None, resume=None) -> int:
    """run_ray with its failures as exit codes: 2 for what the user must change, 1 for a failed run."""
    from deploy.launch import InsecureRayError, JobError, ResourceError, run_ray

    try:
        run_ray(config, out, START_TIME, address=address, resume=resume)
    except (InsecureRayError, ResourceError) as e:
        return _fail(str(e))
    except JobError as e:
        print(f"qfleet: run failed: {e}", file=sys.stderr)
        return 1
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    try:
        config = load(args.config, args.set)
        from deploy.components import env_info

        env_info(config)  # an unknown or unusable env stops here, before Ray starts
    except (ConfigError, EnvError) as e:
        return _fail(str(e))
    out = Path(args.out) if args.out else _default_out(config)
    out.mkdir(parents=True, exist_ok=True)
    if args.local:
        from deploy.local import run_local
        from learner.learner import NoCudaError

        try:
            run_local(config, out, START_TIME)
        except NoCudaError as e:
            return _fail(str(e))
        return 0
    return _run_ray_job(config, out, args.address)


def cmd_resume(args: argparse.Namespace) -> int:
    from deploy import checkpoint
    from deploy.launch import driver_alive, reap_orphans

    run_dir = Path(args.run_dir)
    try:
        config = checkpoint.read_config(run_dir)
        resume = checkpoint.read(run_dir, config.actors.num_collectors)
    except checkpoint.CheckpointError as e:
        return _fail(str(e))
    if (pid := driver_alive(run_dir)) is not None:
        return _fail(f"{run_dir}: in use by a running job (pid {pid}); stop it first")
    reap_orphans(run_dir)  # what a SIGKILLed driver's Ray left behind
    return _run_ray_job(config, run_dir, args.address, resume)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="qfleet", description="Distributed deep Q-learning on Ray.")
    sub = parser.add_subparsers(dest="command", required=True)
    train = sub.add_parser("train", help="train a Q-network (default config: CartPole-v1)")
    train.add_argument("config", nargs="?", default=str(DEFAULT_CONFIG), help="TOML config file")
    train.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key, e.g. learner.lr=3e-4")
    train.add_argument("--out", help="run directory (default: runs/ENV-TIMESTAMP)")
    train.add_argument("--local", action="store_true", help="run every component in this process, without Ray")
    train.add_argument("--address", default=None, help="Ray cluster address (default: RAY_ADDRESS, else an embedded local Ray)")
    train.set_defaults(func=cmd_train)
    resume = sub.add_parser("resume", help="continue a run from its latest checkpoint")
    resume.add_argument("run_dir", help="the run directory of an earlier qfleet train")
    resume.add_argument("--address", default=None, help="Ray cluster address (default: RAY_ADDRESS, else an embedded local Ray)")
    resume.set_defaults(func=cmd_resume)
    from deploy.plan import add_plan_parser

    add_plan_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
