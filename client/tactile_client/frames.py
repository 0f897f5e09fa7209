"""Frames as the service takes them (PNG/JPEG bytes): from bytes, a file path or a numpy uint8 array.

Arrays are encoded as PNG by a small encoder here (zlib, no OpenCV); numpy is needed only to pass arrays.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_COLOUR_TYPE = {1: 0, 2: 4, 3: 2, 4: 6}  # channels -> PNG colour type (grey, grey+alpha, RGB, RGBA)


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_png(array) -> bytes:
    """PNG bytes of a uint8 array: H x W (grey), H x W x 1/2/3/4 (grey, grey+alpha, RGB, RGBA)."""
    import numpy as np

    a = np.asarray(array)
    if a.dtype != np.uint8:
        raise TypeError(f"frames as arrays must be uint8, got {a.dtype}")
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] not in _COLOUR_TYPE or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"a frame array must be H x W or H x W x 1..4, got shape {a.shape}")
    h, w, c = a.shape
    rows = np.ascontiguousarray(a).reshape(h, w * c)
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()  # filter type 0 on every row
    header = struct.pack(">IIBBBBB", w, h, 8, _COLOUR_TYPE[c], 0, 0, 0)
    return _SIGNATURE + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(raw, 6)) + _chunk(b"IEND", b"")


def to_bytes(frame) -> bytes:
    """One frame as PNG/JPEG bytes: bytes as given, a str/Path read from disk, a numpy uint8 array encoded as PNG."""
    if isinstance(frame, (bytes, bytearray, memoryview)):
        return bytes(frame)
    if isinstance(frame, (str, os.PathLike)):
        return Path(frame).read_bytes()
    if hasattr(frame, "__array_interface__") or hasattr(frame, "__array__"):
        return encode_png(frame)
    raise TypeError(f"a frame is bytes, a path or a numpy uint8 array, not {type(frame).__name__}")


def many(frames) -> list[bytes]:
    """A list of frames from one frame or an iterable of them (a 3-D/4-D array is one frame, not many)."""
    if isinstance(frames, (bytes, bytearray, memoryview, str, os.PathLike)) or hasattr(frames, "__array_interface__"):
        return [to_bytes(frames)]
    return [to_bytes(f) for f in frames]
