"""Atomic file writes (a crash or a full disk never leaves a half-written file) and bounded reads."""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO


@contextmanager
def atomic_writer(path: str | Path) -> Iterator[BinaryIO]:
    """A file to write `path` through, piece by piece: renamed over `path` once
    the block ends and the data is on disk; on any failure removed instead."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise


def write_atomic(path: str | Path, data: bytes) -> None:
    """Write to a temporary file beside `path`, fsync it, then rename over `path`.

    On any failure (a full disk, a read-only directory) the temporary file is
    removed and the error raised: `path` keeps its previous content."""
    with atomic_writer(path) as f:
        f.write(data)


class UnsafeFile(OSError):
    """A file not to be read whole: not a regular file (a FIFO would block,
    /dev/zero never ends) or larger than the reader allows."""


def read_bounded(path: str | Path, max_bytes: int, what: str = "this file") -> bytes:
    """A regular file's bytes, if it holds at most max_bytes; UnsafeFile
    (its message names neither the path nor `what` twice) otherwise. Links
    are followed: a link to /dev/zero is a device."""
    path = Path(path)
    info = os.stat(path)  # FileNotFoundError, PermissionError, ... pass through
    if stat.S_ISDIR(info.st_mode):
        raise IsADirectoryError(21, "is a directory", str(path))
    if not stat.S_ISREG(info.st_mode):
        raise UnsafeFile(f"not a regular file (a FIFO, a device or a socket), so not {what}")
    too_large = f"larger than {what} can be ({max_bytes:,} bytes at most)"
    if info.st_size > max_bytes:
        raise UnsafeFile(f"{info.st_size:,} bytes, {too_large}")
    with open(path, "rb") as f:
        data = f.read(max_bytes + 1)  # a file that grew since the stat is caught too
    if len(data) > max_bytes:
        raise UnsafeFile(too_large)
    return data
