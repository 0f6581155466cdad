"""What every command shares: how it is declared (the arguments that name
runs among it), how it is run, how it refuses, and which exit status each
outcome is. More: docs/modules.md.
"""

from __future__ import annotations

import argparse
import contextvars
import sys
import textwrap
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from common.errors import RefusedInput

if TYPE_CHECKING:
    from deploy.cli.store import RunArgument

# The exit statuses, the one map from outcome to code (the README's contract).
# Two error types carry them: common.errors.RefusedInput (every refusal: its
# kinds name the config, env id, run directory, address, device, checkpoint...)
# and deploy.job.errors.JobError (a component the job cannot recover). Once a
# job runs, only InputError and ResourceError (an env its workers cannot
# import, what no node has) are still refusals; any other error is a failed run.
OK = 0  # the run finished (solved, at its budget, or stopped by a signal)
FAILED = 1  # a failure during the run: summary.json says "failed"
REFUSED = 2  # bad input (RefusedInput): config, env id, run directory, address, device, checkpoint
INTERRUPTED = 130  # a signal before anything could be saved: a second Ctrl-C, or one while the command waited to start (128 + SIGINT, as shells say)


def declare(
    subparsers: argparse._SubParsersAction,
    name: str,
    run: Callable[[argparse.Namespace], int],
    help: str,
    description: str,
    epilog: str,
) -> argparse.ArgumentParser:
    """A subcommand: its parser (the description wrapped at 78 columns, examples
    kept as written) and the function that runs it."""
    parser = subparsers.add_parser(
        name,
        help=help,
        description=textwrap.fill(description, 78),
        epilog=epilog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.set_defaults(func=run, run_arguments=[])
    return parser


def reads_runs(parser: argparse.ArgumentParser, *arguments: RunArgument) -> argparse.ArgumentParser:
    """Declare which of a command's arguments name runs: one in an object store
    reaches the command as the path of a local copy (deploy/cli/store.py)."""
    parser.set_defaults(run_arguments=[*parser.get_default("run_arguments"), *arguments])
    return parser


def run(args: argparse.Namespace) -> int:
    """The parsed command run, the runs it reads from an object store copied
    here first and what it wrote into them uploaded after it succeeded."""
    if not args.run_arguments:
        return args.func(args)
    from common import storage
    from deploy.cli.store import local_copies, upload

    try:
        with local_copies(args, args.run_arguments) as uploads:
            status = args.func(args)
            if status == OK:
                upload(uploads)
            return status
    except storage.Interrupted as e:  # a signal while the store was awaited
        return fail(str(e), status=INTERRUPTED)
    except RefusedInput as e:  # RunDirError among them
        return fail(str(e))


class CommandError(Exception):
    """A command's outcome other than OK, raised where it would be printed, under raising()."""

    def __init__(self, message: str, status: int):
        super().__init__(message)
        self.status = status


_raising = contextvars.ContextVar("raising", default=False)


@contextmanager
def raising() -> Iterator[None]:
    """Within it, fail() and run_failed() raise CommandError with their line
    instead of printing it: the Python API (qfleet.train) runs the commands'
    own code and hands their outcomes to its caller as exceptions."""
    token = _raising.set(True)
    try:
        yield
    finally:
        _raising.reset(token)


def fail(message: str, command: str | None = None, status: int = REFUSED) -> int:
    """One line on stderr, naming the command, and its exit status (a refusal unless said otherwise)."""
    if _raising.get():
        raise CommandError(message, status)
    print(f"qfleet {command}: {message}" if command else f"qfleet: {message}", file=sys.stderr)
    return status


def run_failed(message: str) -> int:
    """A job that failed while it ran: one line, and exit status FAILED."""
    if _raising.get():
        raise CommandError(f"run failed: {message}", FAILED)
    print(f"qfleet: run failed: {message}", file=sys.stderr)
    return FAILED
