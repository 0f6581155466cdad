"""`qfleet tune`: a hyperparameter sweep of whole qfleet jobs on Ray Tune (deploy/job/sweep/sweep.py). More: docs/modules.md."""

from __future__ import annotations

import argparse
import importlib.util
import sys
from datetime import datetime
from pathlib import Path

from common.errors import RefusedInput
from deploy.cli.job import add_address_arguments, cluster_address
from deploy.cli.spine import FAILED, INTERRUPTED, OK, declare, fail

TUNE_EXTRA = "pip install 'qfleet[tune]'"

HELP = "sweep a config's hyperparameters on Ray Tune: whole jobs as trials, ASHA, best config to a file"
DESCRIPTION = (
    "Run a hyperparameter sweep: each trial a whole qfleet job (its own placement group), "
    "reported to Ray Tune at each evaluation; poor trials stopped early by ASHA."
)

EPILOG = """\
examples:
  qfleet tune deploy/configs/cartpole.toml \\
      --space deploy/spaces/cartpole-lr-spi.toml --trials 8 --budget-s 60
  # Optuna's TPE, optimising the seconds to the target
  qfleet tune deploy/configs/cartpole.toml \\
      --space deploy/spaces/cartpole-lr-spi.toml --search optuna \\
      --metric time_to_solve
  # after Ctrl-C or a killed driver
  qfleet tune --resume runs/sweep-20261221-210000

the space, here deploy/spaces/cartpole-lr-spi.toml, in the dotted keys --set
takes:
  [learner.lr]
  loguniform = [1e-4, 1e-2]
  [replay.samples_per_insert]
  choice = [1, 2, 4]
(distributions: choice = [...], uniform = [lo, hi], loguniform = [lo, hi],
randint = [lo, hi) )

--metric eval_return: the latest evaluation's mean return (higher is better);
time_to_solve: seconds to the confirmed target, an unsolved trial counting as
two budgets (lower is better). ASHA compares trials at 1/6 and 1/2 of
--budget-s and stops those below the top third.
"""


def add_tune_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    from deploy.job.sweep.sweep import METRICS, SCHEDULERS, SEARCHES

    p = declare(subparsers, "tune", tune_main, HELP, DESCRIPTION, EPILOG)
    p.add_argument("config", nargs="?", metavar="CONFIG", help="the base TOML config (shipped in deploy/configs/)")
    p.add_argument("--space", help="the search space, a TOML file (see below)")
    p.add_argument("--trials", type=int, default=8, help="how many trials (default 8)")
    p.add_argument(
        "--concurrent",
        type=int,
        default=None,
        help="trials at once (default: as many as the cluster's CPUs hold; on one machine more share its CPUs)",
    )
    p.add_argument("--scheduler", choices=SCHEDULERS, default="asha", help="early stopping (default asha)")
    p.add_argument("--search", choices=SEARCHES, default="random", help="how values are drawn (default random)")
    p.add_argument(
        "--metric", choices=list(METRICS), default="eval_return", help="what the sweep optimises (default eval_return)"
    )
    p.add_argument(
        "--budget-s", type=float, default=60.0, help="each trial's wall-clock budget in seconds (default 60)"
    )
    p.add_argument("--seed", type=int, default=None, help="the search's seed (optuna)")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a base config key for every trial"
    )
    p.add_argument("--out", help="the sweep's directory (default runs/sweep-TIMESTAMP)")
    p.add_argument(
        "--resume", metavar="DIR", help="continue an interrupted sweep in DIR (its finished trials are kept)"
    )
    add_address_arguments(p, connect_timeout=False)
    return p


def _spec(args: argparse.Namespace):
    """The sweep's spec from the command line, checked whole (RefusedInput: one line)."""
    from common.config import apply_overrides, load, read_document
    from deploy.job.sweep.space import read_space
    from deploy.job.sweep.sweep import SweepSpec

    if not args.config:
        raise RefusedInput("tune: give a base CONFIG and --space SPACE.toml, or --resume DIR (see qfleet tune --help)")
    if not args.space:
        raise RefusedInput("--space: a search space file is required (e.g. [learner.lr] loguniform = [1e-4, 1e-2])")
    load(args.config, args.set)  # the base config alone is valid (its own one-line errors)
    # Read again as load() read it, includes merged (bounded: a FIFO swapped in meanwhile is refused, not waited on).
    base = apply_overrides(read_document(args.config), args.set)
    space = read_space(args.space, base)
    spec = SweepSpec(
        config_path=args.config,
        base=base,
        space=space,
        trials=args.trials,
        scheduler=args.scheduler,
        search=args.search,
        metric=args.metric,
        budget_s=args.budget_s,
        concurrent=args.concurrent,
        seed=args.seed,
    )
    spec.check()
    return spec


def _need_tune(search: str) -> str | None:
    """The missing extra's line, looked up without importing it (Ray is the job runtime's)."""
    if not (_installed("ray.tune") and _installed("tomli_w")):
        return f"qfleet tune needs Ray Tune: {TUNE_EXTRA}"
    if search == "optuna" and not _installed("optuna"):
        return f"--search optuna needs Optuna: {TUNE_EXTRA}"
    return None


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ImportError:  # a parent package missing
        return False


def _lease_new(out: Path):
    """A new sweep's directory, created empty (or taken empty) and locked for
    this command's life; RefusedInput if it holds files or another qfleet holds it."""
    from deploy.rundir.layout import LOCK_FILE, RunDirError, lock

    def others() -> list[str]:
        try:
            return sorted(p.name for p in out.iterdir() if p.name != LOCK_FILE)  # a lock file alone is no sweep
        except OSError as e:
            raise RunDirError(f"--out {out}: cannot list the sweep's directory ({e.strerror or e})") from None

    if out.exists() and not out.is_dir():
        raise RefusedInput(f"--out {out}: not a directory")
    if out.is_dir() and others():
        raise RefusedInput(f"--out {out}: holds files already (resume a sweep there with --resume {out})")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RunDirError(f"--out {out}: cannot create the sweep's directory ({e.strerror or e})") from None
    held = lock(out)
    if others():  # another tune filled it between the look and the lock
        held.release()
        raise RefusedInput(f"--out {out}: holds files already (resume a sweep there with --resume {out})")
    return held


def tune_main(args: argparse.Namespace) -> int:
    from deploy.job.sweep.sweep import read_spec, refuse_unsafe_outputs
    from deploy.rundir.layout import lock

    # One driver per sweep directory, as per run directory: its lock (an flock
    # on DIR/.qfleet.lock) is held from here to the command's end, so a second
    # tune on DIR is refused before it reads Tune's state or starts a trial.
    try:
        if args.resume:
            out = Path(args.resume)
            if args.config or args.space:
                raise RefusedInput("--resume DIR continues a sweep as it was started: give no CONFIG or --space")
            spec = read_spec(out)
        else:
            spec = _spec(args)
            out = Path(args.out) if args.out else Path("runs") / f"sweep-{datetime.now():%Y%m%d-%H%M%S}"
        missing = _need_tune(spec.search)
        if missing:
            return fail(missing)
        from deploy.job.sweep.sweep import trial_config
        from deploy.tracking import check

        check(trial_config(spec, {}).run.tracking)  # its package, MLflow's address: before any trial
        held = lock(out) if args.resume else _lease_new(out)
        try:
            refuse_unsafe_outputs(out)  # trials.csv or best.toml a FIFO, a device, a link: now, not at the end
        except RefusedInput:
            held.release()
            raise
    except RefusedInput as e:
        return fail(str(e))
    with held:
        return _sweep(args, spec, out)


def _sweep(args: argparse.Namespace, spec, out: Path) -> int:
    """The sweep run under its directory's lock, its table and best config said."""
    from deploy.job.errors import JobError
    from deploy.job.sweep.sweep import run_sweep, table
    from deploy.rundir.layout import RunDirError
    from deploy.rundir.sweep_dir import BEST_FILE, TRIALS_FILE

    address = cluster_address(args)
    where = f"joining the Ray cluster at {address}" if address else "starting an embedded Ray"
    print(f"qfleet tune: {where} (a few seconds) ...; sweep directory {out}", file=sys.stderr, flush=True)
    try:
        rows = run_sweep(spec, out, address=args.address, resume=bool(args.resume))
    # RunDirError before RefusedInput, its base: a sweep directory that fails is a failed sweep.
    except (JobError, RunDirError) as e:
        print(f"qfleet: sweep failed: {e}", file=sys.stderr)
        return FAILED
    except RefusedInput as e:  # a trial's config, the sweep's state, an env, a resource, an insecure Ray
        return fail(str(e))
    except KeyboardInterrupt:
        print(f"qfleet: sweep interrupted; continue it with: qfleet tune --resume {out}", file=sys.stderr)
        return INTERRUPTED
    print(table(rows, spec))
    for r in rows:
        if r["error"]:
            print(f"{r['trial']} failed: {r['error']}", file=sys.stderr)
    done = sum(r["status"] != "unfinished" for r in rows)
    print(f"\n{done} of {len(rows)} trials ended; the table is in {out / TRIALS_FILE}", file=sys.stderr)
    if (out / BEST_FILE).exists():
        print(f"best config: {out / BEST_FILE}  (qfleet train {out / BEST_FILE})", file=sys.stderr)
    if done < len(rows):
        print(f"the sweep is unfinished (interrupted): continue it with qfleet tune --resume {out}", file=sys.stderr)
    return OK
