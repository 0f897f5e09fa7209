"""Decoding camera frames from bytes, safely.

Every way a frame can be bad raises :class:`FrameError`, which the service turns into a 4xx. Pixel
dimensions are read from the PNG/JPEG header *before* decoding, so a tiny file that claims to be
60000x60000 pixels is refused without allocating the image.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

# A TacTip camera frame is at most a few megapixels; 4096x4096 leaves room for any real sensor.
DEFAULT_MAX_SIDE = 4096
DEFAULT_MAX_BYTES = 16 * 1024 * 1024

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class FrameError(ValueError):
    """A frame that cannot be used: undecodable, empty, truncated, oversized or of the wrong kind."""


def _png_header(data: bytes) -> tuple[int, int, int]:
    """(width, height, bit depth) from the IHDR chunk."""
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise FrameError("PNG is truncated before its IHDR header")
    width, height, depth = struct.unpack(">IIB", data[16:25])
    return width, height, depth


_SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_header(data: bytes) -> tuple[int, int, int]:
    """(width, height, precision) from the first start-of-frame segment."""
    i = 2
    n = len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise FrameError("JPEG is malformed: expected a marker")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no length field
            i += 2
            continue
        (seg_len,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in _SOF_MARKERS:
            if i + 9 > n:
                break
            precision, height, width = struct.unpack(">BHH", data[i + 4 : i + 9])
            return width, height, precision
        if marker == 0xDA:  # start of scan before any frame header
            break
        i += 2 + seg_len
    raise FrameError("JPEG is truncated or has no frame header")


def frame_dimensions(data: bytes) -> tuple[int, int, int]:
    """(width, height, bits per sample) read from the header alone."""
    if data[:8] == _PNG_MAGIC:
        return _png_header(data)
    if data[:2] == b"\xff\xd8":
        return _jpeg_header(data)
    raise FrameError("frame is neither PNG nor JPEG")


def frame_size(data: bytes) -> tuple[int, int]:
    """(width, height) from the header alone (:class:`FrameError` if it cannot be read)."""
    if not data:
        raise FrameError("frame is empty (0 bytes)")
    width, height, _ = frame_dimensions(bytes(data[:65536]))
    return width, height


def decode_frame(
    data: bytes, max_side: int = DEFAULT_MAX_SIDE, max_bytes: int = DEFAULT_MAX_BYTES, max_pixels: int | None = None
) -> np.ndarray:
    """PNG/JPEG bytes -> uint8 array, grey ``(H, W)`` or colour ``(H, W, 3)`` in BGR order.

    ``max_pixels`` bounds width x height (checked from the header, like ``max_side``): decoding costs time in
    proportion to the area, so a frame of many pixels is refused before it costs any."""
    if not data:
        raise FrameError("frame is empty (0 bytes)")
    if len(data) > max_bytes:
        raise FrameError(f"frame is {len(data)} bytes; the limit is {max_bytes}")
    width, height, depth = frame_dimensions(bytes(data[:65536]))
    if width == 0 or height == 0:
        raise FrameError(f"frame header claims {width}x{height} pixels")
    if width > max_side or height > max_side:
        raise FrameError(f"frame is {width}x{height} pixels; the limit is {max_side} per side")
    if max_pixels is not None and width * height > max_pixels:
        raise FrameError(f"frame is {width}x{height} = {width * height} pixels; the limit is {max_pixels}")
    if depth != 8:
        raise FrameError(f"frame has {depth}-bit samples; only 8-bit frames are supported")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FrameError("frame could not be decoded (corrupt or truncated)")
    if image.dtype != np.uint8:
        raise FrameError(f"frame decoded to {image.dtype}; only 8-bit frames are supported")
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise FrameError(f"frame has shape {image.shape}; expected grey or colour")
    return image


def read_frame_file(path, **limits) -> np.ndarray:
    """Read and decode a frame file through the same checks as network frames."""
    with open(path, "rb") as f:
        data = f.read()
    try:
        return decode_frame(data, **limits)
    except FrameError as e:
        raise FrameError(f"{path}: {e}") from None


def encode_png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise FrameError("could not encode frame as PNG")
    return buf.tobytes()
