"""What the commands over a run's saved policy (eval, export, serve) share:
which policy they take, said once, and the argument that names it (a run
directory, its checkpoint/ or a file in it; in an object store, read
through a local copy)."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from deploy.cli.spine import reads_runs
from deploy.cli.store import RunArgument

# deploy/tools/policy.py load_policy's choice, as each command's description says it
BEST_POLICY = (
    "a run's best policy (the confirmed one, else the best-scoring one evaluated; --latest: its latest checkpoint)"
)


def add_policy_arguments(
    p: argparse.ArgumentParser, latest_help: str, into_run: Callable[[argparse.Namespace], str] | None = None
) -> argparse.ArgumentParser:
    """RUN_DIR|CHECKPOINT_FILE, declared as naming a run (into_run: as RunArgument's), and
    --latest; added after the command's own options (--help lists a positional apart anyway)."""
    p.add_argument("run", metavar="RUN_DIR|CHECKPOINT_FILE", help="a run directory, its checkpoint/, or a file in it")
    p.add_argument("--latest", action="store_true", help=latest_help)
    return reads_runs(p, RunArgument("run", into_run=into_run))
