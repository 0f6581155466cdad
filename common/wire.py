"""The wire codec: msgpack documents with a versioned envelope; never pickle. More: docs/modules.md."""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from typing import IO, Any

import msgpack
import numpy as np

from common.batch import COLUMNS, SCALARS, BatchError, FrameChunk, TransitionBatch
from common.errors import RefusedInput

FORMAT = "qfleet"
VERSION = 1
_ARRAY_EXT = 1
DTYPES = frozenset({"float32", "float64", "int64", "int32", "uint8", "uint32", "uint64", "bool"})


class WireError(RefusedInput):
    """Bytes that are not a valid qfleet document of the expected kind."""


# dtype -> wire name, and back. (dtype.name is computed in Python on every
# access: a lookup keeps the hot path, a batch per collector chunk, cheap.)
_NAME_OF = {np.dtype(name): name for name in DTYPES}
_DTYPE_OF = {name: np.dtype(name) for name in DTYPES}


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        # Native byte order on the wire: a big-endian float32 is still "float32".
        native = obj.dtype if obj.dtype.isnative else obj.dtype.newbyteorder("=")
        name = _NAME_OF.get(native)
        if name is None:
            raise WireError(f"cannot encode arrays of dtype {obj.dtype}")
        # [dtype, shape, raw] packed by hand around the array's own buffer: one
        # copy of the data here (and one into the document), not three.
        raw = np.ascontiguousarray(obj, dtype=native).reshape(-1).view(np.uint8).data
        head = msgpack.packb([name, list(obj.shape)], use_bin_type=True)
        return msgpack.ExtType(_ARRAY_EXT, b"".join((b"\x93", head[1:], _bin_header(len(raw)), raw)))
    if isinstance(obj, np.generic):
        return obj.item()
    raise WireError(f"cannot encode {type(obj).__name__}")


def _bin_header(size: int) -> bytes:
    """msgpack's bin 8/16/32 header for `size` bytes."""
    if size < 1 << 8:
        return b"\xc4" + size.to_bytes(1, "big")
    if size < 1 << 16:
        return b"\xc5" + size.to_bytes(2, "big")
    return b"\xc6" + size.to_bytes(4, "big")


def _array_from_ext(code: int, data: bytes) -> np.ndarray:
    if code != _ARRAY_EXT:
        raise WireError(f"unknown extension type {code}")
    try:
        dtype, shape, raw = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except WireError:
        raise
    except Exception as e:
        raise WireError(f"malformed array header ({e})") from None
    if not isinstance(dtype, str) or dtype not in DTYPES:
        raise WireError(f"array dtype {dtype!r} is not one of {sorted(DTYPES)}")
    if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise WireError(f"array shape {shape!r} is not a list of non-negative integers")
    if not isinstance(raw, bytes):
        raise WireError("array data is not bytes")
    dt = _DTYPE_OF[dtype]
    if math.prod(shape) * dt.itemsize != len(raw):
        raise WireError(
            f"array of dtype {dtype} and shape {shape} needs {math.prod(shape) * dt.itemsize} bytes, got {len(raw)}"
        )
    # A copy: the result is writable and owns its memory, not the message's.
    return np.frombuffer(raw, dtype=dt).reshape(shape).copy()


def encode(kind: str, body: Any, version: int = VERSION) -> bytes:
    envelope = {"format": FORMAT, "kind": kind, "version": version, "body": body}
    try:
        packed: bytes = msgpack.packb(envelope, default=_default, use_bin_type=True)
        return packed
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise WireError(f"cannot encode {kind}: {e}") from None


def decode(data: bytes, kind: str, version: int = VERSION) -> Any:
    """Return the body of a `kind` document, or raise WireError."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"expected bytes, got {type(data).__name__}")
    try:
        envelope = msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_array_from_ext)
    except WireError:
        raise
    except Exception as e:  # msgpack raises many types for garbage: all mean "not ours"
        raise WireError(f"not a msgpack document ({type(e).__name__}: {e})") from None
    return _body(envelope, kind, version)


def _body(envelope: Any, kind: str | tuple[str, ...], version: int) -> Any:
    """The body of an unpacked envelope of one of the kinds, every field checked."""
    kinds = (kind,) if isinstance(kind, str) else kind
    # Each field's type before its value: an array compared with == is an array.
    if not isinstance(envelope, dict) or not isinstance(envelope.get("format"), str) or envelope["format"] != FORMAT:
        raise WireError("not a qfleet document (missing format marker)")
    got_kind = envelope.get("kind")
    if not isinstance(got_kind, str) or got_kind not in kinds:
        raise WireError(f"expected a {' or '.join(map(repr, kinds))} document, got {shown(got_kind)}")
    got_version = envelope.get("version")
    if type(got_version) is not int or got_version != version:
        raise WireError(f"{got_kind}: unsupported schema version {shown(got_version)} (this build reads {version})")
    if set(envelope) != {"format", "kind", "version", "body"}:
        raise WireError(f"{got_kind}: unexpected envelope keys {sorted(map(repr, envelope))}")
    return envelope["body"]


# -- streams of documents (large files: replay snapshots) -------------------

# One document of a stream holds at most about this much (a snapshot of
# image replay is written and read piece by piece, never as one blob).
STREAM_PART_BYTES = 64 << 20


def write_document(file: IO[bytes], kind: str, body: Any) -> None:
    """Append one document to a stream (a file open for binary writing)."""
    file.write(encode(kind, body))


def read_documents(
    file: IO[bytes], kinds: tuple[str, ...], max_document_bytes: int = 4 * STREAM_PART_BYTES
) -> Iterator[tuple[str, Any]]:
    """Yield (kind, body) of each document of a stream, each checked as decode() checks one."""
    unpacker = msgpack.Unpacker(
        file, raw=False, strict_map_key=True, ext_hook=_array_from_ext, max_buffer_size=max_document_bytes
    )
    while True:
        try:
            envelope = unpacker.unpack()
        except msgpack.OutOfData:
            return
        except WireError:
            raise
        except Exception as e:  # noqa: BLE001 - garbage, truncation, a document beyond the limit
            raise WireError(f"not a stream of msgpack documents ({type(e).__name__}: {e})") from None
        body = _body(envelope, kinds, VERSION)
        yield envelope["kind"], body


def shown(value: Any) -> str:
    """A short description of a foreign value for an error message."""
    if isinstance(value, (str, int, float, bool)) or value is None:
        return repr(value)[:60]
    return type(value).__name__


def require(body: Any, key: str, typ: type | tuple[type, ...], where: str) -> Any:
    """`body[key]`, checked to be a `typ`; raises WireError naming the field."""
    if not isinstance(body, dict):
        raise WireError(f"{where}: expected a map")
    if key not in body:
        raise WireError(f"{where}: missing field {key!r}")
    value = body[key]
    if isinstance(value, bool) and typ in (int, float, (int, float)):
        raise WireError(f"{where}.{key}: expected a number, got a bool")
    if not isinstance(value, typ):
        raise WireError(f"{where}.{key}: expected {typ}, got {type(value).__name__}")
    return value


# -- transition batches -----------------------------------------------------


# The int64 columns travel as uint8 or uint32 when their values fit (an
# action index, a weights version), and are widened back on arrival: a
# CartPole transition is 49 bytes instead of 60, and Ray's cost of an insert
# call grows with its size. A negative value (invalid) travels as is. A
# reader older than this rejects such a batch or sample document with a
# dtype error (snapshots and checkpoints are unchanged): run one qfleet
# version per cluster.
NARROWED_COLUMNS = ("action", "policy_version")
_UNSIGNED_TYPES = (np.uint8, np.uint32)  # wire dtypes (DTYPES)
_UNSIGNED = tuple(np.dtype(t) for t in _UNSIGNED_TYPES)
# Each with its largest value, looked up once, not per chunk.
_UNSIGNED_TOPS = tuple((np.dtype(t), int(np.iinfo(t).max)) for t in _UNSIGNED_TYPES)


def _narrowed(column: np.ndarray) -> np.ndarray:
    if column.dtype != np.int64 or column.size == 0 or column.min() < 0:
        return column
    top = column.max()
    for dtype, dtype_top in _UNSIGNED_TOPS:
        if top <= dtype_top:
            return column.astype(dtype)
    return column


def _to_body(obj: TransitionBatch | FrameChunk, names: Iterable[str]) -> dict[str, Any]:
    """A batch's or chunk's fields as a document body, the narrowable columns narrowed."""
    body = {name: getattr(obj, name) for name in names}
    for name in NARROWED_COLUMNS:
        body[name] = _narrowed(body[name])
    return body


def _widened(columns: dict[str, Any]) -> dict[str, Any]:
    """The narrowed columns back as int64 (in place; returns `columns`)."""
    for name in NARROWED_COLUMNS:
        if columns[name].dtype in _UNSIGNED:
            columns[name] = columns[name].astype(np.int64)
    return columns


def batch_to_body(batch: TransitionBatch) -> dict[str, Any]:
    return _to_body(batch, COLUMNS)


def batch_from_body(body: Any, where: str = "batch", validate: bool = True) -> TransitionBatch:
    """validate=False checks the columns' presence and types only, for a caller
    that validates the batch itself (ReplayShard.insert): once per insert."""
    if not isinstance(body, dict) or set(body) != set(COLUMNS):
        got = sorted(map(repr, body)) if isinstance(body, dict) else type(body).__name__
        raise WireError(f"{where}: expected columns {sorted(COLUMNS)}, got {got}")
    columns = {name: require(body, name, np.ndarray, where) for name in COLUMNS}
    if any(c.ndim == 0 for c in columns.values()):  # even unvalidated, len() must work
        raise WireError(f"{where}: every column needs a batch dimension")
    _widened(columns)
    if not validate:
        return TransitionBatch(**columns)
    try:
        return TransitionBatch(**columns).validate()
    except BatchError as e:
        raise WireError(f"{where}: {e}") from None


def encode_batch(batch: TransitionBatch) -> bytes:
    return encode("batch", batch_to_body(batch))


def decode_batch(data: bytes, validate: bool = True) -> TransitionBatch:
    return batch_from_body(decode(data, "batch"), validate=validate)


# -- frame chunks (image envs) ----------------------------------------------

_CHUNK_FIELDS = ("frames", "lz4", "lz4_sizes", "frame_ids", "source", "obs_frames", "next_obs_frames", *SCALARS)


def chunk_to_body(chunk: FrameChunk) -> dict[str, Any]:
    return _to_body(chunk, _CHUNK_FIELDS)


def encode_chunk(chunk: FrameChunk) -> bytes:
    return encode("frames", chunk_to_body(chunk))


def decode_chunk(data: bytes) -> FrameChunk:
    """A "frames" document as a FrameChunk, its types checked (its values are
    checked by the shard that stores it, against its ObsSpec)."""
    return chunk_from_body(decode(data, "frames"))


def chunk_from_body(body: Any) -> FrameChunk:
    if not isinstance(body, dict) or set(body) != set(_CHUNK_FIELDS):
        got = sorted(map(repr, body)) if isinstance(body, dict) else type(body).__name__
        raise WireError(f"frames: expected fields {sorted(_CHUNK_FIELDS)}, got {got}")
    fields: dict[str, Any] = {}
    for name in _CHUNK_FIELDS:
        value = body[name]
        if name == "lz4":
            if not isinstance(value, (bytes, type(None))):
                raise WireError("frames.lz4: expected bytes or nothing")
        elif name in ("frames", "lz4_sizes"):
            if not isinstance(value, (np.ndarray, type(None))):
                raise WireError(f"frames.{name}: expected an array or nothing")
        elif name == "source":
            if type(value) is not int:
                raise WireError("frames.source: expected an int")
        elif not isinstance(value, np.ndarray) or value.ndim == 0:
            raise WireError(f"frames.{name}: expected an array with a batch dimension")
        fields[name] = value
    return FrameChunk(**_widened(fields))


# -- weight snapshots -------------------------------------------------------


def encode_weights(version: int, arrays: dict[str, np.ndarray]) -> bytes:
    return encode("weights", {"policy_version": int(version), "arrays": dict(arrays)})


def decode_weights(data: bytes) -> tuple[int, dict[str, np.ndarray]]:
    body = decode(data, "weights")
    version = require(body, "policy_version", int, "weights")
    if version < 0:
        raise WireError(f"weights.policy_version: must be >= 0, got {version}")
    arrays = require(body, "arrays", dict, "weights")
    for name, value in arrays.items():
        check_weight_array(f"weights.arrays.{name}", value)
    return version, arrays


# No trained Q-network has a parameter near this; one that does is corrupt
# (or diverged) and would give inf Q on ordinary inputs.
MAX_ABS_WEIGHT = 1e6


def check_weight_array(where: str, value: Any) -> None:
    """A parameter array as a network may use it, else WireError naming `where`."""
    if not isinstance(value, np.ndarray) or value.dtype != np.float32:
        raise WireError(f"{where}: expected a float32 array")
    if value.size and not np.all(np.isfinite(value)):
        raise WireError(f"{where}: contains NaN or inf")
    if value.size and float(np.abs(value).max()) > MAX_ABS_WEIGHT:
        raise WireError(f"{where}: values beyond +-{MAX_ABS_WEIGHT:g} (a corrupted or diverged network)")
