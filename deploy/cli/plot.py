"""`qfleet plot`: a run's learning curves and health as one PNG, several runs
or a sweep's trials overlaid (deploy/tools/plot.py draws)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from common.files import UnsafeFile, refuse_unless_regular
from deploy.cli.spine import OK, declare, fail, reads_runs
from deploy.cli.store import RunArgument
from deploy.rundir.layout import METRICS_FILE
from deploy.rundir.storage import PLOT_FILES
from deploy.rundir.sweep_dir import is_sweep
from deploy.tools.plot import EXTRA_HINT, PlotError, plot_runs, read_run, with_sweeps
from deploy.tools.runs import not_a_run

HELP = "draw runs' returns, throughput, policy lag and samples per insert to a PNG"
DESCRIPTION = "Plot one or more runs' metrics.jsonl to a PNG, the runs overlaid."

EPILOG = """\
examples:
  qfleet plot runs/CartPole-v1-20250101-120000   # writes that run's plot.png
  qfleet plot runs/seed0 runs/seed1 runs/seed2 --out seeds.png
  # every trial of a sweep, labelled by its values
  qfleet plot runs/sweep-20261221-210000

needs matplotlib: pip install 'qfleet[plot]'
"""


def add_plot_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `plot` on the CLI's subparsers; its func is `plot_main`."""
    p = declare(subparsers, "plot", plot_main, HELP, DESCRIPTION, EPILOG)
    p.add_argument(
        "run_dirs",
        nargs="+",
        metavar="RUN_DIR",
        help="run directories (each with a metrics.jsonl), or a sweep's directory",
    )
    p.add_argument(
        "--out", default=None, help="the PNG to write (default: RUN_DIR/plot.png for one run, plot.png for several)"
    )
    # One run in a store gets its plot.png back.
    return reads_runs(p, RunArgument("run_dirs", files=PLOT_FILES, into_run=lambda args: "plot.png"))


def plot_main(args: argparse.Namespace) -> int:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return fail(f"matplotlib is not installed; {EXTRA_HINT}", "plot")
    given = [Path(d) for d in args.run_dirs]
    for d in given:
        problem = _not_a_run_dir(d)
        if problem:
            return fail(problem, "plot")
    out = Path(args.out) if args.out else (given[0] / "plot.png" if len(given) == 1 else Path("plot.png"))
    if out.suffix.lower() != ".png":
        return fail(f"--out {out}: must be a .png file", "plot")
    try:
        refuse_unless_regular(out, "a plot")  # a device, a FIFO, a directory, a link: refused before drawing
    except UnsafeFile as e:
        return fail(str(e), "plot")
    run_dirs, names = with_sweeps(given)
    if not run_dirs:
        return fail(f"{given[0]}: a sweep with no trial metrics yet", "plot")
    try:
        runs = [read_run(d, name) for d, name in zip(run_dirs, names)]
    except PlotError as e:
        return fail(str(e), "plot")
    for run in runs:
        if run.batch_size is None:
            print(
                f"qfleet plot: {run.name}: no usable config.json, so its samples per insert is left out",
                file=sys.stderr,
            )
    try:
        plot_runs(runs, out)
    except UnsafeFile as e:  # planted while it drew: still refused, nothing written through it
        return fail(str(e), "plot")
    except OSError as e:
        return fail(f"cannot write {out}: {e.strerror or e}", "plot")
    print(out)
    return OK


def _not_a_run_dir(path: Path) -> str | None:
    """Why `path` cannot be plotted as a run or a sweep, in one line (None: it may be)."""
    if not path.exists():
        return f"{path}: no such directory"
    if not path.is_dir():
        return f"{path}: a file, not a run directory (give the directory that holds {METRICS_FILE})"
    if is_sweep(path) or os.path.lexists(path / METRICS_FILE):
        return None
    return not_a_run(path, "give them")
