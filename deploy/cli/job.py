"""What `qfleet train` and `qfleet resume` share: the cluster arguments
(tune's --address too), the checks made before Ray starts, taking hold of
the run directory, and the job itself run with its failures as exit codes."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path

from common import storage
from common.errors import RefusedInput
from deploy.cli.spine import FAILED, INTERRUPTED, OK, fail, run_failed
from deploy.cli.store import reaching
from deploy.rundir.run_dir import RunDir

ADDRESS_HELP = "Ray cluster address (default: RAY_ADDRESS, else an embedded local Ray)"


def add_address_arguments(p: argparse.ArgumentParser, connect_timeout: bool = True) -> None:
    """--address (and --connect-timeout, how long joining it may take)."""
    p.add_argument("--address", default=None, help=ADDRESS_HELP)
    if connect_timeout:
        p.add_argument(
            "--connect-timeout",
            type=float,
            default=30.0,  # deploy/job/ray/ray_session.py CONNECT_TIMEOUT_S, not imported here: it imports ray
            metavar="SECONDS",
            help="the most joining the --address cluster may take, its check included (default: 30)",
        )


def cluster_address(args: argparse.Namespace) -> str | None:
    """The cluster the job joins: --address, else RAY_ADDRESS; None: an embedded Ray (or --local)."""
    return args.address or os.environ.get("RAY_ADDRESS")


def address_refused(args: argparse.Namespace, stop) -> int | None:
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


def check_device(config, address: str | None) -> None:
    """learner.device = "cuda" with no GPU here is refused before Ray starts
    (on a cluster, where the GPU is elsewhere, run_ray asks the cluster)."""
    if config.learner.device != "cuda" or address or os.environ.get("RAY_ADDRESS"):
        return
    import torch

    if not torch.cuda.is_available():
        from deploy.job.errors import ResourceError

        raise ResourceError("learner.device = 'cuda' but torch sees no CUDA device here (use 'auto' or 'cpu')")


def check_tracking(config) -> None:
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


def warn_process_budget(config, info) -> None:
    """An embedded Ray's processes against this machine's: a warning line where they crowd it."""
    from deploy.job.components import check_process_budget

    warning = check_process_budget(config, info)
    if warning:
        print(warning, file=sys.stderr, flush=True)


def hold(where: str, remote: Callable, local: Callable, stop):
    """The run directory taken (claimed or locked): remote() for an object
    store URI, its waits given up on a signal, else local(); or the exit
    status of its refusal (an int), nothing of the run having started."""
    try:
        return reaching(where, remote, stop) if storage.is_uri(where) else local()
    except storage.Interrupted as e:  # a signal while the store was awaited: nothing started
        return fail(str(e), status=INTERRUPTED)
    except RefusedInput as e:  # RunDirError among them
        return fail(str(e))


def stored(status: int, held) -> int:
    """The command's exit status once the run directory `held` is let go (a
    store's last upload among it): FAILED where the store missed some of the run."""
    return FAILED if status == OK and getattr(held, "problem", None) else status


def run_job(config, run_dir: RunDir, args: argparse.Namespace, stop, resume=None) -> int:
    """The job, with its failures as exit codes: 2 for what the user must change, 1 for a failed run."""
    from deploy.job.errors import InputError, JobError, ResourceError
    from deploy.job.process.signals import Stopped

    try:
        if args.local:
            from deploy.job.local import run_local

            run_local(config, run_dir, args.started, resume=resume, stop=stop)
        else:
            _run_on_ray(config, run_dir, args, stop, resume)
    except (InputError, ResourceError) as e:  # found once Ray started, still the user's to change
        return fail(str(e))
    except Stopped as e:  # a signal while the cluster was joined: nothing of the run had started
        return fail(str(e), status=INTERRUPTED)
    except (JobError, RefusedInput) as e:  # anything else once the job runs (its run directory failing): a failed run
        return run_failed(str(e))
    return OK


def _run_on_ray(config, run_dir: RunDir, args: argparse.Namespace, stop, resume) -> None:
    address = cluster_address(args)
    # Ray's start-up takes seconds: say so at once (not as a "qfleet:" line, which is kept for errors).
    where = f"joining the Ray cluster at {address}" if address else "starting an embedded Ray"
    print(f"{config.env.id}: {where} (a few seconds) ...; run directory {run_dir.root}", file=sys.stderr, flush=True)
    from deploy.job.ray.launch import run_ray

    run_ray(
        config,
        run_dir,
        args.started,
        address=args.address,
        resume=resume,
        stop=stop,
        connect_timeout_s=args.connect_timeout,
    )
