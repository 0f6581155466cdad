"""`qfleet`: train, resume, plan, learn tabular, list, plot, evaluate and export runs from the command line. More: docs/modules.md."""

from __future__ import annotations

import time

START_TIME = time.time()  # before the heavy imports: times count from the command's start

import argparse
import os
import sys
import textwrap
from contextlib import ExitStack, contextmanager
from datetime import datetime
from pathlib import Path

from common import storage
from common.config import load
from common.errors import RefusedInput
from deploy.cli.spine import FAILED, INTERRUPTED, OK, declare, fail, run_failed
from deploy.rundir.run_dir import RunDir

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "cartpole.toml"

TRAIN_HELP = "train a Q-network (default config: CartPole-v1)"
TRAIN_DESCRIPTION = (
    "Train a Q-network: collectors, replay shards and a learner on an embedded local Ray (or a cluster "
    "with --address, or this one process with --local), until the config's target is confirmed or its "
    "budget is spent. The run directory holds the result."
)

TRAIN_EPILOG = """\
examples:
  # CartPole-v1 (deploy/configs/cartpole.toml), embedded local Ray
  qfleet train
  qfleet train deploy/configs/gridworld.toml --local
  qfleet train --set actors.num_collectors=4 --set replay.num_shards=2 \\
      --out runs/four
"""
RESUME_HELP = "continue a run from its latest checkpoint"
RESUME_DESCRIPTION = (
    "Continue an interrupted or killed run from its latest checkpoint (learner, counters, exploration, "
    "replay snapshots), within what is left of its budgets. A run that is over (solved, or at its "
    "budget) is refused."
)

RESUME_EPILOG = """\
examples:
  qfleet resume runs/four             # continue from runs/four/checkpoint/
  qfleet resume runs/four --address ray://head:10001
"""


def _default_out(config) -> Path:
    from deploy.rundir.layout import free_default

    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return free_default(Path("runs") / f"{config.env.id.replace('/', '_').replace(':', '_')}-{stamp}")


def _check_device(config, address: str | None) -> None:
    """learner.device = "cuda" with no GPU here is refused before Ray starts
    (on a cluster, where the GPU is elsewhere, run_ray asks the cluster)."""
    if config.learner.device != "cuda" or address or os.environ.get("RAY_ADDRESS"):
        return
    import torch

    if not torch.cuda.is_available():
        from deploy.job.errors import ResourceError

        raise ResourceError("learner.device = 'cuda' but torch sees no CUDA device here (use 'auto' or 'cpu')")


def _check_tracking(config) -> None:
    """run.tracking's package and server address, refused (TrackingError) before Ray starts; and
    the plot the tracker is handed at the run's end (deploy/tools draws it, which the job may not import)."""
    if config.run.tracking == "none":
        return
    from deploy.job.monitor import END_OF_RUN_FILES
    from deploy.tracking import check

    check(config.run.tracking)
    if _plot_for_tracker not in END_OF_RUN_FILES:
        END_OF_RUN_FILES.append(_plot_for_tracker)


def _plot_for_tracker(run_dir: Path) -> Path | None:
    """RUN_DIR/plot.png drawn from its metrics.jsonl where matplotlib is installed (qfleet plot's own drawing)."""
    try:
        import matplotlib  # noqa: F401 - only asking whether it is there
    except ImportError:
        return None
    from deploy.tools.plot import plot_runs, read_run

    out = run_dir / "plot.png"
    plot_runs([read_run(run_dir, run_dir.name)], out)
    return out


def _run_job(config, run_dir, args: argparse.Namespace, stop, resume=None) -> int:
    """The job, with its failures as exit codes: 2 for what the user must change, 1 for a failed run."""
    from deploy.job.errors import InputError, JobError, ResourceError
    from deploy.job.process.signals import Stopped

    try:
        if args.local:
            from deploy.job.local import run_local

            run_local(config, run_dir, _started(args), resume=resume, stop=stop)
        else:
            address = args.address or os.environ.get("RAY_ADDRESS")
            # Ray's start-up takes seconds: say so at once (not as a "qfleet:" line, which is kept for errors).
            where = f"joining the Ray cluster at {address}" if address else "starting an embedded Ray"
            print(
                f"{config.env.id}: {where} (a few seconds) ...; run directory {run_dir.root}",
                file=sys.stderr,
                flush=True,
            )
            from deploy.job.ray.launch import run_ray

            run_ray(
                config,
                run_dir,
                _started(args),
                address=args.address,
                resume=resume,
                stop=stop,
                connect_timeout_s=args.connect_timeout,
            )
    except (InputError, ResourceError) as e:  # found once Ray started, still the user's to change
        return fail(str(e))
    except Stopped as e:  # a signal while the cluster was joined: nothing of the run had started
        return fail(str(e), status=INTERRUPTED)
    except (JobError, RefusedInput) as e:  # anything else once the job runs (its run directory failing): a failed run
        return run_failed(str(e))
    return OK


def _started(args: argparse.Namespace) -> float:
    """When the run's command started: this process's start, or a Python caller's own call (qfleet.train)."""
    return getattr(args, "started", START_TIME)


def _config_of(args: argparse.Namespace):
    """The run's validated config: args.config is a TOML path, or a Config a Python caller built (qfleet.train)."""
    from common.config import Config, apply_overrides, from_dict

    if isinstance(args.config, Config):
        return from_dict(apply_overrides(args.config.to_dict(), args.set)) if args.set else args.config
    return load(args.config, args.set)


def cmd_train(args: argparse.Namespace) -> int:
    from deploy.job.process.signals import graceful_stop
    from deploy.rundir.layout import claim

    # Installed first: a Ctrl-C while Ray starts is a clean stop, not a traceback.
    with graceful_stop() as stop:
        refused = _address_refused(args, stop)  # before the run directory is claimed: nothing is left behind
        if refused is not None:
            return refused
        try:
            config = _config_of(args)
            from common.specs import env_info
            from deploy.job.components import check_fits_memory, check_process_budget

            info = env_info(config)  # an unknown or unusable env stops here, before Ray starts
            if not (args.address or os.environ.get("RAY_ADDRESS")):
                check_fits_memory(config, info)
                warning = None if args.local else check_process_budget(config, info)  # --local: one process
                if warning:
                    print(warning, file=sys.stderr, flush=True)
            _check_device(config, args.address)
            _check_tracking(config)
        except RefusedInput as e:  # a config, env, space or checkpoint refused; a missing device
            return fail(str(e))
        remote = bool(args.out) and storage.is_uri(args.out)
        try:
            if remote:  # an object store: a leased prefix, worked on through a local copy (deploy/rundir/storage.py)
                from deploy.rundir.storage import claim_remote

                grace_s = config.run.storage_grace_s  # the store's answers awaited this long, now and during the run
                held = _reaching(
                    args.out, lambda: claim_remote(args.out, force=args.force, stop=stop, grace_s=grace_s), stop
                )
            else:
                held = claim(storage.local_path(args.out) if args.out else _default_out(config), force=args.force)
        except storage.Interrupted as e:  # a signal while the store was awaited: nothing started
            return fail(str(e), status=INTERRUPTED)
        except RefusedInput as e:  # RunDirError among them
            return fail(str(e))
        with held as path:
            status = _run_job(config, RunDir(path, args.out if remote else None), args, stop)
        return FAILED if status == OK and getattr(held, "problem", None) else status  # the store missed some of the run


def cmd_resume(args: argparse.Namespace) -> int:
    from common.specs import env_info, net_spec
    from deploy.job.process.session import reap_orphans
    from deploy.job.process.signals import graceful_stop
    from deploy.rundir import checkpoint
    from deploy.rundir.layout import finished, lock

    remote = storage.is_uri(args.run_dir)
    with graceful_stop() as stop:
        refused = _address_refused(args, stop)  # before the run is locked and read
        if refused is not None:
            return refused
        try:
            if remote:
                from deploy.rundir.storage import lock_remote

                held = _reaching(
                    args.run_dir, lambda: lock_remote(args.run_dir, with_snapshots=args.local, stop=stop), stop
                )
            else:
                held = lock(storage.local_path(args.run_dir))
        except storage.Interrupted as e:  # a signal while the store was awaited: nothing started
            return fail(str(e), status=INTERRUPTED)
        except RefusedInput as e:  # RunDirError among them
            return fail(str(e))
        with held as run_dir:
            done = finished(run_dir)
            if done:  # a resume would only rewrite its summary, past its budget
                return fail(f"{args.run_dir}: this run is finished ({done}); there is nothing to resume")
            try:
                config = checkpoint.read_config(run_dir)
                resume = checkpoint.read(run_dir, config.actors.num_collectors)
                # Checked whole before Ray starts: shapes, finiteness, Adam, RNG, this run's network.
                info = env_info(config)
                checkpoint.check_learner_state(run_dir, resume[0], config.learner, net_spec(config, info))
                _check_device(config, args.address)
                _check_tracking(config)
                _replay_fits(args, config, info, str(run_dir) if args.local or not remote else args.run_dir)
                if not (args.local or args.address or os.environ.get("RAY_ADDRESS")):  # an embedded Ray's processes
                    from deploy.job.components import check_process_budget

                    warning = check_process_budget(config, info)
                    if warning:
                        print(warning, file=sys.stderr, flush=True)
            except RefusedInput as e:
                return fail(
                    str(e).replace(str(run_dir), args.run_dir) if remote else str(e)
                )  # the URI, not its local copy
            reap_orphans(run_dir)  # what a SIGKILLed driver's Ray left behind
            status = _run_job(config, RunDir(run_dir, args.run_dir if remote else None), args, stop, resume)
        return FAILED if status == OK and getattr(held, "problem", None) else status


def _address_refused(args: argparse.Namespace, stop) -> int | None:
    """The exit status of a refused cluster address (--address or RAY_ADDRESS, checked
    before anything of the run is made), of --local with one, or of a signal
    while it was checked; None where there is nothing to refuse."""
    if not (args.address or (not args.local and os.environ.get("RAY_ADDRESS"))):
        return None
    from deploy.job.process.signals import Stopped, interruptible
    from deploy.job.ray.ray_session import check_address

    try:
        interruptible(lambda: check_address(args.address, args.local, args.connect_timeout), stop, "checking --address")
    except RefusedInput as e:
        return fail(str(e))
    except Stopped as e:
        return fail(str(e), status=INTERRUPTED)
    return None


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


def _reaching(uri: str, action, stop=None):
    """action() on an object store, its failures (no such bucket, no
    credentials, no endpoint, no answer in time) as one RunDirError line; a
    signal meanwhile (on `stop`, else on one installed for the call) gives up
    the call that waits, as storage.Interrupted."""
    from deploy.job.process.signals import graceful_stop
    from deploy.rundir.layout import RunDirError

    with graceful_stop(stop) as stop:

        def signalled(waited: float) -> str | None:
            return f"stopped by {stop.signal_name} while waiting for the store" if stop.is_set() else None

        try:
            with storage.give_up_when(signalled):
                return action()
        except storage.GaveUp as e:
            if stop.is_set():
                raise storage.Interrupted(str(e)) from None
            raise
        except RefusedInput:  # RunDirError among them: already one line
            raise
        except Exception as e:  # noqa: BLE001 - botocore, aiohttp and fsspec raise many types; the user needs one line
            first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
            raise RunDirError(f"{uri}: cannot use this run storage ({type(e).__name__}: {first})") from None


@contextmanager
def _local_copies(args: argparse.Namespace):
    """eval, export, plot, runs and serve of an object store URI read a local copy
    (deploy/rundir/storage.py), kept while the command runs; export's default --out goes back to the run."""
    from deploy.rundir.layout import RunDirError
    from deploy.rundir.storage import PLOT_FILES, RUNS_FILES, local_copy

    uploads: list[tuple[Path, str]] = []
    with ExitStack() as stack:

        def copy(uri: str, **kw) -> str:
            # Entered inside _reaching: the listing and the downloads happen on entry.
            return str(_reaching(uri, lambda: stack.enter_context(local_copy(uri, **kw))))

        out = getattr(args, "out", None)
        if out is not None and storage.is_uri(out):
            raise RunDirError(
                f"--out {out}: write to a local file (a run's own {Path(str(out)).name} goes into the run: leave --out out)"
            )

        if args.command in ("eval", "export", "serve") and storage.is_uri(args.run):
            uri, args.run = args.run, copy(args.run)
            if args.command == "export" and args.out is None:
                from deploy.tools.export import DEFAULT_FILES

                args.out = Path(args.run) / DEFAULT_FILES.get(args.format, "policy.onnx")
                uploads.append((args.out, storage.join(uri, args.out.name)))
        elif args.command == "plot":
            uris = [d for d in args.run_dirs if storage.is_uri(d)]
            args.run_dirs = [copy(d, files=PLOT_FILES) if storage.is_uri(d) else d for d in args.run_dirs]
            if uris and args.out is None and len(args.run_dirs) == 1:  # RUN_DIR/plot.png: back into the run
                args.out = str(Path(args.run_dirs[0]) / "plot.png")
                uploads.append((Path(args.out), storage.join(uris[0], "plot.png")))
        elif args.command == "runs" and storage.is_uri(args.dir):
            args.dir = copy(args.dir, files=RUNS_FILES, what="runs", depth=1)
        yield uploads


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("qfleet")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"


def _shipped_configs() -> str:
    return ", ".join(sorted(p.stem for p in DEFAULT_CONFIG.parent.glob("*.toml")))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="qfleet", description="Distributed deep Q-learning on Ray.")
    parser.add_argument("--version", action="version", version=f"qfleet {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    train = declare(sub, "train", cmd_train, TRAIN_HELP, textwrap.fill(TRAIN_DESCRIPTION, 78), TRAIN_EPILOG)
    train.add_argument(
        "config",
        nargs="?",
        metavar="CONFIG",
        default=str(DEFAULT_CONFIG),
        help=f"TOML config file (default: deploy/configs/cartpole.toml; shipped in deploy/configs/: {_shipped_configs()})",
    )
    train.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key, e.g. learner.lr=3e-4"
    )
    train.add_argument("--out", help="run directory (default: runs/ENV-TIMESTAMP)")
    train.add_argument(
        "--local", action="store_true", help="run every component in this process, without Ray (no --address)"
    )
    train.add_argument(
        "--address", default=None, help="Ray cluster address (default: RAY_ADDRESS, else an embedded local Ray)"
    )
    train.add_argument(
        "--connect-timeout",
        type=float,
        default=30.0,  # deploy/job/ray/ray_session.py CONNECT_TIMEOUT_S, not imported here: it imports ray
        metavar="SECONDS",
        help="the most joining the --address cluster may take, its check included (default: 30)",
    )
    train.add_argument(
        "--force",
        action="store_true",
        help="if --out holds an earlier run, move it aside to OUT.old-TIMESTAMP (never deleted)",
    )
    resume = declare(sub, "resume", cmd_resume, RESUME_HELP, textwrap.fill(RESUME_DESCRIPTION, 78), RESUME_EPILOG)
    resume.add_argument("run_dir", metavar="RUN_DIR", help="the run directory of an earlier qfleet train")
    resume.add_argument(
        "--address", default=None, help="Ray cluster address (default: RAY_ADDRESS, else an embedded local Ray)"
    )
    resume.add_argument(
        "--connect-timeout",
        type=float,
        default=30.0,  # as train's
        metavar="SECONDS",
        help="the most joining the --address cluster may take, its check included (default: 30)",
    )
    resume.add_argument("--local", action="store_true", help="continue in this process, without Ray (no --address)")
    resume.add_argument(
        "--drop-replay",
        action="store_true",
        help="remove the run's replay snapshots and go on with an empty replay (when config.json no longer fits them)",
    )
    from deploy.cli.eval import add_eval_parser
    from deploy.cli.export import add_export_parser
    from deploy.cli.plan import add_plan_parser
    from deploy.cli.plot import add_plot_parser
    from deploy.cli.runs import add_runs_parser
    from deploy.cli.serve import add_serve_parser
    from deploy.cli.tabular import add_tabular_parser
    from deploy.cli.tune import add_tune_parser

    add_plan_parser(sub)
    add_tabular_parser(sub)
    add_runs_parser(sub)
    add_plot_parser(sub)
    add_eval_parser(sub)
    add_export_parser(sub)
    add_serve_parser(sub)
    add_tune_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    if argv is None:  # the command itself (tests call main(argv) under their own capture)
        from common.terminal import survive_lost_output

        survive_lost_output()  # `| head`, a closed terminal: the run goes on, its output dropped
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:  # bare `qfleet`: what it can do
        parser.print_help()
        return OK
    if args.command in ("eval", "export", "plot", "runs", "serve"):
        try:
            with _local_copies(args) as uploads:
                status = args.func(args)
                if status == 0:
                    for local, uri in uploads:
                        _reaching(uri, lambda local=local, uri=uri: storage.put_file(local, uri))
                        print(f"{local.name}: uploaded to {uri}", file=sys.stderr)
                return status
        except storage.Interrupted as e:  # a signal while the store was awaited
            return fail(str(e), status=INTERRUPTED)
        except RefusedInput as e:  # RunDirError among them
            return fail(str(e))
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
