"""Typed exceptions for the service's JSON errors ``{"error", "status", "code"}``."""

from __future__ import annotations


class TactileError(Exception):
    """An error answer of the service (or a failure to reach it: status 0)."""

    def __init__(self, status: int, code: str, message: str, retry_after: float | None = None, body=None):
        super().__init__(f"{status} {code}: {message}")
        self.status = status
        self.code = code
        self.message = message
        self.retry_after = retry_after
        self.body = body


class Invalid(TactileError):
    """400 / 413 / 422: the request (a frame, a field) is not acceptable."""


class Unauthorized(TactileError):
    """401: no API key was sent."""


class Forbidden(TactileError):
    """403: the key is wrong, or the service has none configured."""


class NotFound(TactileError):
    """404: unknown sensor, model or version."""


class Conflict(TactileError):
    """409: e.g. a sensor with this id exists."""


class Unresolvable(Conflict):
    """409 with code ``unresolvable``: a reference points at a version the store does not have."""


class Overloaded(TactileError):
    """503: queue full, model loading, ...; ``retry_after`` (seconds) says when to try again."""


class StoreFull(TactileError):
    """507: the model store has no room."""


class StreamClosed(TactileError):
    """The stream could not be (re)opened, or the service closed it for good (policy, message too big)."""


_BY_STATUS = {400: Invalid, 413: Invalid, 422: Invalid, 401: Unauthorized, 403: Forbidden, 404: NotFound}
_BY_STATUS.update({409: Conflict, 503: Overloaded, 507: StoreFull})


def error_for(status: int, code: str, message: str, retry_after: float | None = None, body=None) -> TactileError:
    if status == 409 and code == "unresolvable":
        cls = Unresolvable
    else:
        cls = _BY_STATUS.get(status, TactileError)
    return cls(status, code, message, retry_after=retry_after, body=body)


def from_response(response) -> TactileError:
    """The exception for an httpx error response."""
    try:
        body = response.json()
    except ValueError:
        body = None
    if isinstance(body, dict):
        message = str(body.get("error") or body.get("detail") or response.text)
        code = str(body.get("code") or "error")
    else:
        message, code = response.text or response.reason_phrase, "error"
    retry = response.headers.get("retry-after")
    try:
        retry_after = float(retry) if retry is not None else None
    except ValueError:
        retry_after = None
    return error_for(response.status_code, code, message, retry_after, body)
