"""Structural check of a safetensors file without loading it (and without torch or pickle).

The format is: 8 bytes little-endian ``N``, then ``N`` bytes of UTF-8 JSON mapping tensor names to
``{"dtype", "shape", "data_offsets": [begin, end]}`` (plus an optional ``"__metadata__"`` of strings), then the
tensor data. The offsets are relative to the end of the header, must tile the data region exactly (contiguous,
no gaps, no overlap) and each tensor's byte length must equal ``prod(shape) * itemsize``. This mirrors the checks
the safetensors library itself makes, so a file that passes here loads there; doing it ourselves means a hostile
header is refused before anything is allocated from it.
"""

from __future__ import annotations

import json
import math
import os
import struct
from pathlib import Path
from typing import Any

from model_store.errors import IntegrityError

# The safetensors library refuses headers above 100 MB; so do we, before reading them.
MAX_HEADER_BYTES = 100_000_000
MAX_NDIM = 64

# Bits per element for every dtype safetensors defines (sub-byte float types included).
DTYPE_BITS: dict[str, int] = {
    "BOOL": 8,
    "U8": 8,
    "I8": 8,
    "F8_E5M2": 8,
    "F8_E4M3": 8,
    "F8_E8M0": 8,
    "I16": 16,
    "U16": 16,
    "F16": 16,
    "BF16": 16,
    "I32": 32,
    "U32": 32,
    "F32": 32,
    "I64": 64,
    "U64": 64,
    "F64": 64,
    "C64": 64,
    "F4": 4,
    "F6_E2M3": 6,
    "F6_E3M2": 6,
}


# First opcodes a protocol 0/1 pickle typically starts with (GLOBAL, MARK, EMPTY_LIST/DICT/TUPLE, ...).
_OLD_PICKLE_FIRST = frozenset(b"c(]})NIFSVLKJG")


def _sniff_foreign(head: bytes, last: bytes) -> str | None:
    """Name the format of a file that failed the safetensors check, for a clearer refusal (never to load it).

    Only consulted after the structural check failed: a valid safetensors file can start with 0x80 0x02 too.
    """
    if len(head) >= 2 and head[0] == 0x80 and 2 <= head[1] <= 5:
        return "a Python pickle (torch.save legacy / pickle.dump); pickles can run code and are never loaded"
    if head.startswith(b"PK\x03\x04"):
        return "a zip archive (the torch.save format, which contains a pickle); it is never loaded"
    if head[:1] and head[0] in _OLD_PICKLE_FIRST and last == b".":
        return "a protocol 0/1 Python pickle; pickles can run code and are never loaded"
    return None


def read_safetensors_header(path: str | Path, label: str | None = None) -> dict[str, Any]:
    """Validate ``path`` as a well-formed safetensors file and return its header.

    Returns ``{"tensors": {name: {"dtype", "shape", "data_offsets"}}, "metadata": {...}, "data_bytes": int}``.
    Raises :class:`IntegrityError` naming ``label`` (default: the path) for anything malformed, for a pickle or
    torch zip file, or for a header whose claimed size is larger than the file or than 100 MB.
    """
    label = label or str(path)
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    with os.fdopen(fd, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        head = f.read(8)
        try:
            return _parse(f, head, size, label)
        except IntegrityError as exc:
            last = b""
            if size:
                f.seek(size - 1)
                last = f.read(1)
            foreign = _sniff_foreign(head, last)
            if foreign:
                raise IntegrityError(f"{label}: not a safetensors file: it is {foreign}") from exc
            raise


def _parse(f, head: bytes, size: int, label: str) -> dict[str, Any]:
    def bad(why: str) -> IntegrityError:
        return IntegrityError(f"{label}: malformed safetensors file: {why}")

    if len(head) < 8:
        raise bad(f"file is {size} bytes, shorter than the 8-byte header length")
    (n,) = struct.unpack("<Q", head)
    # Both checks come before reading, so a garbled length never turns into an allocation.
    if n > MAX_HEADER_BYTES:
        raise bad(f"header claims {n} bytes (limit {MAX_HEADER_BYTES})")
    if n > size - 8:
        raise bad(f"header claims {n} bytes but the file has only {size - 8} after the length (truncated?)")
    if n < 2:
        raise bad(f"header length {n} is too small for a JSON object")
    raw = f.read(n)
    if len(raw) != n:
        raise bad("file shrank while being read")
    if raw[:1] != b"{":
        raise bad("header does not start with '{'")
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise bad(f"header is not valid UTF-8 JSON ({type(exc).__name__})") from None
    if not isinstance(header, dict):
        raise bad("header is not a JSON object")

    metadata = header.pop("__metadata__", None) or {}
    if not isinstance(metadata, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()
    ):
        raise bad("__metadata__ must map strings to strings")
    if not header:
        raise bad("contains no tensors")

    data_bytes = size - 8 - n
    spans: list[tuple[int, int, str]] = []
    for name, info in header.items():
        if not isinstance(info, dict):
            raise bad(f"tensor {name!r}: entry is not an object")
        dtype, shape, offsets = info.get("dtype"), info.get("shape"), info.get("data_offsets")
        if dtype not in DTYPE_BITS:
            raise bad(f"tensor {name!r}: unknown dtype {dtype!r}")
        if not isinstance(shape, list) or len(shape) > MAX_NDIM or not all(type(d) is int and d >= 0 for d in shape):
            raise bad(f"tensor {name!r}: shape must be a list of at most {MAX_NDIM} non-negative integers")
        if not isinstance(offsets, list) or len(offsets) != 2 or not all(type(o) is int and o >= 0 for o in offsets):
            raise bad(f"tensor {name!r}: data_offsets must be two non-negative integers")
        begin, end = offsets
        if end < begin:
            raise bad(f"tensor {name!r}: data_offsets end {end} < begin {begin}")
        bits = math.prod(shape) * DTYPE_BITS[dtype]
        if bits % 8:
            raise bad(f"tensor {name!r}: {dtype} x {shape} is not a whole number of bytes")
        if end - begin != bits // 8:
            raise bad(f"tensor {name!r}: {dtype} x {shape} needs {bits // 8} bytes, offsets span {end - begin}")
        spans.append((begin, end, name))

    spans.sort()
    cursor = 0
    for begin, end, name in spans:
        if begin != cursor:
            what = "overlaps the previous tensor" if begin < cursor else f"leaves a gap at byte {cursor}"
            raise bad(f"tensor {name!r} {what}")
        cursor = end
    if cursor != data_bytes:
        if cursor > data_bytes:
            raise bad(f"tensors need {cursor} bytes of data but the file has {data_bytes} (truncated)")
        raise bad(f"{data_bytes - cursor} trailing bytes after the last tensor")
    return {"tensors": header, "metadata": metadata, "data_bytes": data_bytes}
