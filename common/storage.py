"""Where a run's files live: a local path, or an object store URI. More: docs/modules.md."""

from __future__ import annotations

import os
import posixpath
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

from common import files
from common.errors import RefusedInput

STORAGE_EXTRA = "the `storage` extra: pip install -e '.[storage]'"


class StorageError(RefusedInput):
    """A location that cannot be used: a scheme with no filesystem installed, a store that refuses us."""


def is_uri(location: str | Path) -> bool:
    """True for scheme://... other than file:// (which is a local path)."""
    text = str(location)
    scheme, sep, _ = text.partition("://")
    return bool(sep) and scheme.isidentifier() and scheme != "file" and "/" not in scheme


def local_path(location: str | Path) -> Path:
    text = str(location)
    return Path(text[len("file://") :] if text.startswith("file://") else text)


def join(location: str | Path, *names: str) -> str:
    if is_uri(location):
        return posixpath.join(str(location).rstrip("/"), *names)
    return str(local_path(location).joinpath(*names))


def _fs(location: str):
    """(fsspec filesystem, path within it); StorageError in one line if the scheme's library is missing."""
    try:
        import fsspec
    except ImportError:
        raise StorageError(f"{location}: an object store run directory needs {STORAGE_EXTRA}") from None
    try:
        # No listings cache: other processes (the shards, a second command) change the store under us.
        return fsspec.core.url_to_fs(location, use_listings_cache=False)
    except ImportError as e:  # fsspec knows the scheme, its library is not installed
        raise StorageError(f"{location}: {str(e).strip().splitlines()[0]} ({STORAGE_EXTRA} installs s3fs)") from None
    except ValueError as e:  # no filesystem has this scheme
        raise StorageError(f"{location}: {e}") from None


def exists(location: str | Path) -> bool:
    if not is_uri(location):
        return local_path(location).exists()
    fs, path = _fs(str(location))
    return fs.exists(path)


@contextmanager
def atomic_writer(location: str | Path) -> Iterator[BinaryIO]:
    if not is_uri(location):
        with files.atomic_writer(local_path(location)) as f:
            yield f
        return
    fs, path = _fs(str(location))
    f = fs.open(path, "wb")
    try:
        yield f
        f.close()  # the upload's commit: the object appears now, whole
    except BaseException:
        # Not committed: the store keeps the object it had. A buffered file
        # (s3fs's) aborts its multipart upload and is marked closed, so
        # nothing commits it later; others commit only on close().
        discard = getattr(f, "discard", None)
        if discard is not None:
            discard()
            try:
                f.closed = True
            except AttributeError:  # a BytesIO-based file (memory://, tests only: stored when opened, so not atomic)
                pass
        raise


def write_bytes(location: str | Path, data: bytes) -> None:
    with atomic_writer(location) as f:
        f.write(data)


@contextmanager
def open_read(location: str | Path) -> Iterator[BinaryIO]:
    if not is_uri(location):
        with open(local_path(location), "rb") as f:
            yield f
        return
    fs, path = _fs(str(location))
    with fs.open(path, "rb") as f:
        yield f


def read_bounded(location: str | Path, max_bytes: int, what: str = "this file") -> bytes:
    """The object's (or file's) bytes if at most max_bytes; UnsafeFile otherwise."""
    if not is_uri(location):
        return files.read_bounded(local_path(location), max_bytes, what)
    fs, path = _fs(str(location))
    info = fs.info(path)  # FileNotFoundError passes through
    if info.get("type") == "directory":
        raise IsADirectoryError(21, "is a directory", str(location))
    size = info.get("size") or 0
    if size > max_bytes:
        raise files.UnsafeFile(f"{size:,} bytes, larger than {what} can be ({max_bytes:,} bytes at most)")
    # One ranged GET: a whole version of the object even while it is being
    # replaced (a file object's later reads would find a newer ETag).
    data = fs.cat_file(path, start=0, end=max_bytes + 1)
    if len(data) > max_bytes:
        raise files.UnsafeFile(f"larger than {what} can be ({max_bytes:,} bytes at most)")
    return data


def create_exclusive(location: str, data: bytes) -> bool:
    """Write the object only if none is there (S3's conditional PUT,
    If-None-Match: *); False if one was. Object stores only."""
    fs, path = _fs(location)
    try:
        with fs.open(path, "xb") as f:
            f.write(data)
    except FileExistsError:
        return False
    except OSError as e:  # some stores report the failed precondition as a plain error
        if "precondition" in str(e).lower() or "412" in str(e):
            return False
        raise
    return True


def put_file(local: Path, location: str) -> None:
    fs, path = _fs(location)
    fs.put_file(str(local), path)


def get_file(location: str, local: Path) -> None:
    fs, path = _fs(location)
    local.parent.mkdir(parents=True, exist_ok=True)
    fs.get_file(path, str(local))


def listdir(location: str) -> dict[str, int]:
    """Every object under location (recursively): its name relative to location -> size."""
    fs, root = _fs(location)
    root = root.rstrip("/")
    try:
        found = fs.find(root, detail=True)
    except FileNotFoundError:
        return {}
    return {p[len(root) + 1 :]: int(info.get("size") or 0) for p, info in found.items() if p.startswith(root + "/")}


def remove(location: str) -> None:
    if not is_uri(location):
        local_path(location).unlink(missing_ok=True)
        return
    fs, path = _fs(location)
    try:
        fs.rm_file(path)
    except FileNotFoundError:
        pass


# Where the store is, not who we are: what a job forwards to its Ray workers
# (a node's credentials are its own: an instance role, a KubeRay service
# account, its environment; secrets never travel in a runtime_env).
ENDPOINT_SETTINGS = ("AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3", "AWS_DEFAULT_REGION", "AWS_REGION")


def endpoint_environment() -> dict[str, str]:
    return {k: os.environ[k] for k in ENDPOINT_SETTINGS if k in os.environ}
