"""The commands' side of an object store (`s3://...` where a run directory
goes): its failures as one line, and the local copies of the runs a command
reads, with what the command writes into such a run put back after it
(deploy/rundir/storage.py holds the leases and the copies themselves)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Collection, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TypeVar

from common import storage
from common.errors import RefusedInput
from deploy.rundir.run_dir import RunDir

T = TypeVar("T")


def reaching(uri: str, action: Callable[[], T], stop=None) -> T:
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


@dataclass(frozen=True)
class RunArgument:
    """A command's argument that names runs (one, or a list): a run in an
    object store is read through a local copy of `files` (None: what a policy
    needs, local_copy's default), `depth` 1 for a folder of runs. `into_run`
    names the file the command writes into its one run when --out is left out
    (export's policy.onnx, plot's plot.png): for a run in a store, it goes
    back there once the command succeeds."""

    dest: str
    files: Collection[str] | None = None
    what: str = "run"
    depth: int = 0
    into_run: Callable[[argparse.Namespace], str] | None = None


def _refuse_remote_out(args: argparse.Namespace) -> None:
    from deploy.rundir.layout import RunDirError

    out = getattr(args, "out", None)
    if out is not None and storage.is_uri(out):
        raise RunDirError(
            f"--out {out}: write to a local file (a run's own {Path(str(out)).name} goes into the run: leave --out out)"
        )


@contextmanager
def local_copies(args: argparse.Namespace, arguments: list[RunArgument]) -> Iterator[list[tuple[Path, str]]]:
    """The runs `arguments` name, each store URI replaced in `args` by the
    path of its local copy (kept while the block runs; a local path is left as
    given); yields the (local file, URI) pairs to upload once the command has
    succeeded."""
    _refuse_remote_out(args)
    uploads: list[tuple[Path, str]] = []
    with ExitStack() as stack:
        for argument in arguments:
            given = getattr(args, argument.dest)
            runs = [_reached(stack, argument, where) for where in (given if isinstance(given, list) else [given])]
            paths = [str(run.path) if isinstance(run, RunDir) else run for run in runs]
            setattr(args, argument.dest, paths if isinstance(given, list) else paths[0])
            run = runs[0]
            if argument.into_run and len(runs) == 1 and isinstance(run, RunDir) and args.out is None:
                args.out = run.path / argument.into_run(args)
                uploads.append((args.out, run.join(args.out.name)))
        yield uploads


def _reached(stack: ExitStack, argument: RunArgument, where: str) -> RunDir | str:
    """A store URI's run as a RunDir (its local copy made on `stack`), a local path as given."""
    if not storage.is_uri(where):
        return where
    from deploy.rundir.storage import local_copy

    kw = {"files": argument.files} if argument.files is not None else {}
    # Entered inside reaching(): the listing and the downloads happen on entry.
    copy = reaching(
        where, lambda: stack.enter_context(local_copy(where, what=argument.what, depth=argument.depth, **kw))
    )
    return RunDir(Path(copy), where)


def upload(uploads: list[tuple[Path, str]]) -> None:
    """What a command wrote into runs kept in a store, put there."""
    for local, uri in uploads:
        reaching(uri, partial(storage.put_file, local, uri))
        print(f"{local.name}: uploaded to {uri}", file=sys.stderr)
