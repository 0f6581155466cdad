"""A run directory as one value: the local path this process reads and
writes, and, for a run kept in an object store, the URI that path is the
local copy of (deploy/rundir/storage.py). Handed from the CLI to every room
that writes or reads a run, instead of a path and a URI travelling apart."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from common import storage


@dataclass(frozen=True)
class RunDir:
    path: Path
    uri: str | None = None  # the object store's run this path mirrors; None: the path is the run

    @classmethod
    def of(cls, where: RunDir | Path | str, uri: str | None = None) -> RunDir:
        """A RunDir from a RunDir (as it is), or a local path (with the store URI it mirrors, if any)."""
        if isinstance(where, RunDir):
            return where
        return cls(Path(where), uri)

    @property
    def root(self) -> str:
        """Where the run lives, as its user names it: the store URI, else the local path."""
        return self.uri if self.uri is not None else str(self.path)

    @property
    def shared_root(self) -> str:
        """Where processes on other nodes reach it: the store URI, else the absolute local path
        (reachable from other nodes only on a filesystem they all mount there)."""
        return self.uri if self.uri is not None else str(self.path.resolve())

    @property
    def remote(self) -> bool:
        return self.uri is not None

    def join(self, name: str) -> str:
        """A file of the run, where the run lives (the store's key for a remote run)."""
        return storage.join(self.root, name)

    def __str__(self) -> str:
        return self.root
