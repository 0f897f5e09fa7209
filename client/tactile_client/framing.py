"""The hand framing of ``WS /v1/stream``: ``[1 byte: n][n bytes: sensor id, UTF-8][frame bytes]``.

One module for both ends: the client packs, the server can unpack with the same code.
"""

from __future__ import annotations


class FramingError(ValueError):
    """A hand message that does not follow ``[n > 0][n bytes UTF-8 id][frame]``."""


def pack(sensor: str, frame: bytes) -> bytes:
    """One hand message: ``sensor``'s id (1..255 UTF-8 bytes) before ``frame``."""
    sid = sensor.encode("utf-8")
    if not 0 < len(sid) < 256:
        raise FramingError(f"a sensor id must be 1..255 UTF-8 bytes, got {len(sid)}")
    return bytes([len(sid)]) + sid + bytes(frame)


def unpack(data: bytes) -> tuple[str, bytes]:
    """``(sensor id, frame bytes)`` of one hand message; FramingError when it is malformed."""
    if len(data) < 2 or data[0] == 0 or len(data) < 1 + data[0]:
        raise FramingError("malformed hand message: expected [1 byte id length n > 0][n bytes sensor id][frame bytes]")
    n = data[0]
    try:
        sensor = bytes(data[1 : 1 + n]).decode("utf-8")
    except UnicodeDecodeError:
        raise FramingError("malformed hand message: the sensor id is not UTF-8") from None
    return sensor, bytes(data[1 + n :])
