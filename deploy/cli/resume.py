"""`qfleet resume`: an earlier run continued from its latest checkpoint, its
run directory locked (locally, or as a leased prefix of an object store) and
its checkpoint checked whole before the job starts. More: docs/modules.md."""

from __future__ import annotations

import argparse
import sys

from common import storage
from common.errors import RefusedInput
from deploy.cli import job
from deploy.cli.spine import declare, fail
from deploy.rundir.run_dir import RunDir

HELP = "continue a run from its latest checkpoint"
DESCRIPTION = (
    "Continue an interrupted or killed run from its latest checkpoint (learner, counters, exploration, "
    "replay snapshots), within what is left of its budgets. A run that is over (solved, or at its "
    "budget) is refused."
)

EPILOG = """\
examples:
  qfleet resume runs/four             # continue from runs/four/checkpoint/
  qfleet resume runs/four --address ray://head:10001
"""


def add_resume_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `resume` on the CLI's subparsers; its func is `resume_main`."""
    p = declare(subparsers, "resume", resume_main, HELP, DESCRIPTION, EPILOG)
    p.add_argument("run_dir", metavar="RUN_DIR", help="the run directory of an earlier qfleet train")
    job.add_address_arguments(p)
    p.add_argument("--local", action="store_true", help="continue in this process, without Ray (no --address)")
    p.add_argument(
        "--drop-replay",
        action="store_true",
        help="remove the run's replay snapshots and go on with an empty replay (when config.json no longer fits them)",
    )
    return p


def resume_main(args: argparse.Namespace) -> int:
    from deploy.job.process.signals import graceful_stop

    with graceful_stop() as stop:
        from deploy.rundir.layout import lock
        from deploy.rundir.storage import lock_remote

        refused = job.address_refused(args, stop)  # before the run is locked and read
        if refused is not None:
            return refused
        held = job.hold(
            args.run_dir,
            lambda: lock_remote(args.run_dir, with_snapshots=args.local, stop=stop),
            lambda: lock(storage.local_path(args.run_dir)),
            stop,
        )
        if isinstance(held, int):
            return held
        with held as path:
            status = _resume(RunDir(path, args.run_dir if storage.is_uri(args.run_dir) else None), args, stop)
        return job.stored(status, held)


def _resume(run_dir: RunDir, args: argparse.Namespace, stop) -> int:
    """The locked run continued, or the exit status of its refusal."""
    from deploy.job.process.session import reap_orphans
    from deploy.rundir import checkpoint
    from deploy.rundir.layout import finished

    done = finished(run_dir.path)
    if done:  # a resume would only rewrite its summary, past its budget
        return fail(f"{args.run_dir}: this run is finished ({done}); there is nothing to resume")
    try:
        config = checkpoint.read_config(run_dir.path)
        resume = checkpoint.read(run_dir.path, config.actors.num_collectors)
        _check_resumable(run_dir, args, config, resume)
    except RefusedInput as e:  # the URI, not its local copy
        return fail(str(e).replace(str(run_dir.path), args.run_dir) if run_dir.remote else str(e))
    reap_orphans(run_dir.path)  # what a SIGKILLed driver's Ray left behind
    return job.run_job(config, run_dir, args, stop, resume)


def _check_resumable(run_dir: RunDir, args: argparse.Namespace, config, resume) -> None:
    """Checked whole before Ray starts (RefusedInput): shapes, finiteness, Adam, RNG, this run's network;
    the device, the tracker, the replay snapshots and an embedded Ray's processes."""
    from common.specs import env_info, net_spec
    from deploy.rundir import checkpoint

    info = env_info(config)
    checkpoint.check_learner_state(run_dir.path, resume[0], config.learner, net_spec(config, info))
    job.check_device(config, args.address)
    job.check_tracking(config)
    _replay_fits(args, config, info, str(run_dir.path) if args.local or not run_dir.remote else args.run_dir)
    if not (args.local or job.cluster_address(args)):  # an embedded Ray's processes
        job.warn_process_budget(config, info)


def _replay_fits(args: argparse.Namespace, config, info, root: str) -> None:
    """Refuse (CheckpointError) a resume whose config.json no longer fits its
    replay snapshots (their shards would start empty, said only in
    summary.json), before Ray starts; with --drop-replay, remove them."""
    from deploy.rundir import checkpoint

    problems = checkpoint.snapshot_mismatches(root, config, info.obs)
    if args.drop_replay:
        dropped = checkpoint.drop_snapshots(root)
        print(f"qfleet: --drop-replay: {dropped} replay snapshot(s) removed; the replay starts empty", file=sys.stderr)
    elif problems:
        raise checkpoint.CheckpointError(
            f"{args.run_dir}: its replay snapshots do not fit config.json ({'; '.join(problems)}); put those keys "
            f"back, or `qfleet resume {args.run_dir} --drop-replay` to go on with an empty replay"
        )
