"""`qfleet runs`: one line per run directory under DIR, so a folder of runs
reads at a glance (deploy/tools/runs.py reads them)."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

from deploy.cli.spine import OK, declare, fail, reads_runs
from deploy.cli.store import RunArgument
from deploy.rundir.storage import RUNS_FILES
from deploy.tools.runs import SORT_KEYS, format_table, read_run, read_runs, sort_runs

HELP = "list the runs in a directory: env, solved, best eval, steps, wall time, status"
DESCRIPTION = "One line per run directory under DIR: what it trained and how it ended."

EPILOG = """\
examples:
  qfleet runs                          # every run under runs/
  qfleet runs runs/ --sort best-eval --reverse
  qfleet runs /mnt/shared/runs --json

columns: name, env, solved, time to solve (s, from the command's start),
best eval (the best screening mean return, at the run's run.eval_epsilon),
eval ε (that epsilon, where a run's is not 0: greedy), q error (max |Q - Q*|,
where a run's env has an exact model), env steps, wall (s), status (running,
finished, interrupted, failed, resumable or unknown). --json gives every
field, eval_epsilon included.
"""


def add_runs_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `runs` on the CLI's subparsers; its func is `runs_main`."""
    p = declare(subparsers, "runs", runs_main, HELP, DESCRIPTION, EPILOG)
    reads_runs(p, RunArgument("dir", files=RUNS_FILES, what="runs", depth=1))  # each run directly under the prefix
    p.add_argument(
        "dir", nargs="?", default="runs", metavar="DIR", help="the folder of run directories (default runs/)"
    )
    p.add_argument(
        "--sort",
        choices=list(SORT_KEYS),
        default="name",
        metavar="COLUMN",
        help=f"the column to sort by, missing values last (default name): {', '.join(SORT_KEYS)}",
    )
    p.add_argument("--reverse", action="store_true", help="sort in descending order")
    p.add_argument("--json", action="store_true", help="print one JSON list instead of a table")
    return p


def runs_main(args: argparse.Namespace) -> int:
    folder = Path(args.dir)
    if not folder.is_dir():
        if folder.exists():
            return fail(f"{folder}: not a directory (give the folder that holds run directories)", "runs")
        return fail(f"{folder}: no such directory", "runs")
    rows = sort_runs(read_runs(folder), args.sort, args.reverse)
    if args.json:
        print(json.dumps([asdict(r) for r in rows]))
    elif rows:
        print(format_table(rows))
    elif read_run(folder) is not None:  # given a run, not the folder of runs
        print(f"no runs in {folder}: it is a run directory itself (qfleet runs {folder.parent})", file=sys.stderr)
    else:
        print(f"no runs in {folder}", file=sys.stderr)
    return OK
