"""`qfleet train`: a new run, its config checked whole and its run directory
claimed (locally, or as a leased prefix of an object store) before the job
starts (deploy/job/ runs it). More: docs/modules.md."""

from __future__ import annotations

import argparse
import sys
from datetime import datetime
from pathlib import Path

from common import storage
from common.config import load
from common.errors import RefusedInput
from deploy.cli import job
from deploy.cli.spine import OK, declare, fail
from deploy.rundir.run_dir import RunDir

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "cartpole.toml"

HELP = "train a Q-network (default config: CartPole-v1)"
DESCRIPTION = (
    "Train a Q-network: collectors, replay shards and a learner on an embedded local Ray (or a cluster "
    "with --address, or this one process with --local), until the config's target is confirmed or its "
    "budget is spent. The run directory holds the result."
)

EPILOG = """\
examples:
  # CartPole-v1 (deploy/configs/cartpole.toml), embedded local Ray
  qfleet train
  qfleet train deploy/configs/gridworld.toml --local
  qfleet train --set actors.num_collectors=4 --set replay.num_shards=2 \\
      --out runs/four
  # the config a run would use, its include merged and --set applied
  qfleet train deploy/configs/minatar-breakout.toml --print-config
"""


def add_train_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `train` on the CLI's subparsers; its func is `train_main`."""
    p = declare(subparsers, "train", train_main, HELP, DESCRIPTION, EPILOG)
    shipped = ", ".join(sorted(path.stem for path in DEFAULT_CONFIG.parent.glob("*.toml")))
    config_help = f"TOML config file (default: deploy/configs/cartpole.toml; shipped in deploy/configs/: {shipped})"
    p.add_argument("config", nargs="?", metavar="CONFIG", default=str(DEFAULT_CONFIG), help=config_help)
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key, e.g. learner.lr=3e-4"
    )
    p.add_argument("--out", help="run directory (default: runs/ENV-TIMESTAMP)")
    p.add_argument(
        "--local", action="store_true", help="run every component in this process, without Ray (no --address)"
    )
    job.add_address_arguments(p)
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the config the run would use (its include merged, --set applied) as TOML, and exit",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="if --out holds an earlier run, move it aside to OUT.old-TIMESTAMP (never deleted)",
    )
    return p


def default_out(config) -> Path:
    """runs/ENV-TIMESTAMP, a free name (a suffix where another run has it)."""
    from deploy.rundir.layout import free_default

    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return free_default(Path("runs") / f"{config.env.id.replace('/', '_').replace(':', '_')}-{stamp}")


def config_of(args: argparse.Namespace):
    """The run's validated config: args.config is a TOML path, or a Config a Python caller built (qfleet.train)."""
    from common.config import Config, apply_overrides, from_dict

    if isinstance(args.config, Config):
        return from_dict(apply_overrides(args.config.to_dict(), args.set)) if args.set else args.config
    return load(args.config, args.set)


def _checked_config(args: argparse.Namespace):
    """The config, with its env, memory, processes, device and tracking checked before Ray starts (RefusedInput)."""
    from common.specs import env_info
    from deploy.job.components import check_fits_memory

    config = config_of(args)
    info = env_info(config)  # an unknown or unusable env stops here, before Ray starts
    if not job.cluster_address(args):
        check_fits_memory(config, info)
        if not args.local:  # --local: one process
            job.warn_process_budget(config, info)
    job.check_device(config, args.address)
    job.check_tracking(config)
    return config


def print_config(args: argparse.Namespace) -> int:
    """The config as a run would take it, whole, as TOML that `qfleet train` reads back; nothing starts."""
    from common.config import to_toml

    try:
        config = config_of(args)
    except RefusedInput as e:
        return fail(str(e))
    sys.stdout.write(to_toml(config))
    return OK


def train_main(args: argparse.Namespace) -> int:
    if args.print_config:
        return print_config(args)
    from deploy.job.process.signals import graceful_stop

    # Installed first: a Ctrl-C while Ray starts is a clean stop, not a traceback.
    with graceful_stop() as stop:
        from deploy.rundir.layout import claim
        from deploy.rundir.storage import claim_remote

        refused = job.address_refused(args, stop)  # before the run directory is claimed: nothing is left behind
        if refused is not None:
            return refused
        try:
            config = _checked_config(args)
        except RefusedInput as e:  # a config, env, space or checkpoint refused; a missing device
            return fail(str(e))
        out = args.out or ""
        grace_s = config.run.storage_grace_s  # the store's answers awaited this long, now and during the run
        held = job.hold(  # an object store: a leased prefix, worked on through a local copy (deploy/rundir/storage.py)
            out,
            lambda: claim_remote(out, force=args.force, stop=stop, grace_s=grace_s),
            lambda: claim(storage.local_path(out) if out else default_out(config), force=args.force),
            stop,
        )
        if isinstance(held, int):
            return held
        with held as path:
            status = job.run_job(config, RunDir(path, out if storage.is_uri(out) else None), args, stop)
        return job.stored(status, held)
