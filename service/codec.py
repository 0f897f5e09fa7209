"""Turning request payloads into frame bytes, with an error that names the bad element."""

from __future__ import annotations

import base64
import binascii

from service.errors import ApiError, too_large
from service.settings import Settings
from tactile.frames import FrameError, frame_size


def check_frame_count(n: int, settings: Settings, what: str = "frames") -> None:
    if n > settings.max_frames_per_request:
        raise too_large(
            f"{n} {what} in one request; the limit is {settings.max_frames_per_request} (TACTILE_MAX_FRAMES_PER_REQUEST)"
        )
    if n == 0:
        raise ApiError(422, f"no {what} given", code="no_frames")


def decode_base64_frames(items: list, settings: Settings, where: str = "frames") -> list[bytes]:
    """Base64 strings -> bytes; 400 naming the first element that is not base64, 413 for an oversized one, and the
    pixel budgets of :func:`check_frame_pixels` checked frame by frame as they are decoded (a request whose first
    frame is over the limit costs the decoding of that frame's header, not of the whole request)."""
    out = []
    budget = PixelBudget(settings, where, len(items))
    # A base64 string is 4/3 the size of its bytes: refuse oversized frames before decoding them.
    max_chars = (settings.max_frame_bytes * 4) // 3 + 4
    for i, item in enumerate(items):
        if not isinstance(item, str):
            raise ApiError(400, f"{where}[{i}] must be a base64 string, got {type(item).__name__}", code="bad_base64")
        if len(item) > max_chars:
            raise too_large(f"{where}[{i}] is larger than the frame limit of {settings.max_frame_bytes} bytes")
        try:
            # The PNG/JPEG header first (IHDR is in the first 33 bytes; a JPEG's frame header within a few KB).
            budget.add(i, base64.b64decode(item[:_HEADER_CHARS], validate=True) if len(item) > _HEADER_CHARS else None)
            data = base64.b64decode(item, validate=True)
        except (binascii.Error, ValueError):
            raise ApiError(400, f"{where}[{i}] is not valid base64", code="bad_base64") from None
        if len(item) <= _HEADER_CHARS:
            budget.add(i, data)
        out.append(data)
    return out


_HEADER_CHARS = 4 * 16384  # base64 of the first 48 KiB of a frame


class PixelBudget:
    """The pixel limits of one request, fed one frame header at a time (see :func:`check_frame_pixels`)."""

    def __init__(self, settings: Settings, where: str, count: int):
        self.settings = settings
        self.where = where
        self.count = count
        self.total = 0

    def add(self, i: int, head: bytes | None) -> None:
        if head is None:
            return
        s = self.settings
        try:
            width, height = frame_size(head)
        except FrameError:
            return  # left to the decoder, which names what is wrong with it
        if width > s.max_frame_side or height > s.max_frame_side:
            return  # the decoder's own side check names it
        pixels = width * height
        if pixels > s.max_frame_pixels:
            at = f"frame {i}: " if self.count > 1 else ""
            raise ApiError(
                422,
                f"{at}frame is {width}x{height} = {pixels} pixels; the limit is {s.max_frame_pixels} "
                "a frame (TACTILE_MAX_FRAME_PIXELS)",
                code="bad_frame",
            )
        self.total += pixels
        if self.total > s.max_request_pixels:
            raise too_large(
                f"the {self.count} {self.where} hold more than {s.max_request_pixels} pixels, the limit "
                "a request (TACTILE_MAX_REQUEST_PIXELS): send fewer or smaller frames per request"
            )


def check_frame_pixels(frames: list[bytes], settings: Settings, where: str = "frames") -> None:
    """Bound what decoding a request will cost, from the PNG/JPEG headers alone (nothing is decoded): 422 for a frame
    over ``max_frame_pixels``, 413 for a request whose frames together are over ``max_request_pixels``. A frame
    whose header cannot be read is left to the decoder, which names what is wrong with it."""
    budget = PixelBudget(settings, where, len(frames))
    for i, data in enumerate(frames):
        budget.add(i, data)
