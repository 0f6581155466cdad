"""`qfleet`: train, resume, plan, learn tabular, list, plot, evaluate and export runs from the command line.
This module is the parser and the dispatch; each command is deploy/cli/NAME.py. More: docs/modules.md."""

from __future__ import annotations

import time

START_TIME = time.time()  # before the heavy imports: times count from the command's start

import argparse
import sys

from deploy.cli.spine import OK, run


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("qfleet")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    """`qfleet` and its subcommands, each registered by its own module (the order --help lists them in)."""
    from deploy.cli.eval import add_eval_parser
    from deploy.cli.export import add_export_parser
    from deploy.cli.plan import add_plan_parser
    from deploy.cli.plot import add_plot_parser
    from deploy.cli.resume import add_resume_parser
    from deploy.cli.runs import add_runs_parser
    from deploy.cli.serve import add_serve_parser
    from deploy.cli.tabular import add_tabular_parser
    from deploy.cli.train import add_train_parser
    from deploy.cli.tune import add_tune_parser

    parser = argparse.ArgumentParser(prog="qfleet", description="Distributed deep Q-learning on Ray.")
    parser.add_argument("--version", action="version", version=f"qfleet {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    add_train_parser(sub)
    add_resume_parser(sub)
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
    args.started = START_TIME  # a Python caller's own call sets its own (qfleet.train)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
