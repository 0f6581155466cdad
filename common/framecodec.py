"""Frames compressed one by one with lz4 (`replay.compression = "lz4"`). More: docs/modules.md."""

from __future__ import annotations

import lz4.block
import numpy as np

from common.errors import RefusedInput


class FrameCodecError(RefusedInput):
    """Compressed frames that do not decompress to frames of the expected size."""


def compress_pieces(frames: np.ndarray) -> list[bytes]:
    """Each frame compressed on its own."""
    return [lz4.block.compress(np.ascontiguousarray(f).tobytes(), store_size=False) for f in frames]


def join(pieces: list[bytes]) -> tuple[bytes, np.ndarray]:
    """(the pieces back to back, their sizes as uint32): how they travel."""
    return b"".join(pieces), np.array([len(p) for p in pieces], dtype=np.uint32)


def compress(frames: np.ndarray) -> tuple[bytes, np.ndarray]:
    """(the frames compressed back to back, their compressed sizes as uint32)."""
    return join(compress_pieces(frames))


def split(blob: bytes, sizes: np.ndarray) -> list[bytes]:
    ends = np.cumsum(sizes, dtype=np.int64)
    starts = ends - sizes
    view = memoryview(blob)
    return [bytes(view[a:b]) for a, b in zip(starts.tolist(), ends.tolist())]


def decompress(pieces: list[bytes], frame_shape: tuple[int, ...], dtype) -> np.ndarray:
    """The frames, shape (len(pieces), *frame_shape); FrameCodecError for a piece
    that is not an lz4 block of exactly one frame."""
    dtype = np.dtype(dtype)
    size = int(np.prod(frame_shape)) * dtype.itemsize
    out = np.empty((len(pieces), size), dtype=np.uint8)
    for i, piece in enumerate(pieces):
        try:
            raw = lz4.block.decompress(piece, uncompressed_size=size)
        except lz4.block.LZ4BlockError as e:
            raise FrameCodecError(f"frame {i}: not an lz4 frame of {size} bytes ({e})") from None
        if len(raw) != size:
            raise FrameCodecError(f"frame {i}: decompresses to {len(raw)} bytes, expected {size}")
        out[i] = np.frombuffer(raw, dtype=np.uint8)
    return out.view(dtype).reshape(len(pieces), *frame_shape)
