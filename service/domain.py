"""The serving path's words: whose frame goes first, and what it can refuse.

Everything between a transport and the model raises only the errors below (and the store's own
:class:`model_store.StoreError`); :mod:`service.errors` alone turns them into HTTP answers and WebSocket messages,
so ``POST /v1/predict``, ``/v2/.../infer`` and ``WS /v1/stream`` cannot disagree about what went wrong.
"""

from __future__ import annotations

from enum import IntEnum


class Priority(IntEnum):
    """Whose frame goes first, in the decoding pool and in a model's batch queue (lower goes first)."""

    STREAM = 0  # a hand's control loop waits on each frame
    BATCH = 1  # a lab waits on the whole request

    @property
    def label(self) -> str:
        """The value of the ``priority`` label of the frame metrics."""
        return self.name.lower()


class ServingError(Exception):
    """A frame or request the serving path refuses. ``code`` is the machine name clients see."""

    code = "serving_error"

    def __init__(self, message: str, code: str | None = None):
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code


class QueueFull(ServingError):
    """A model's batch queue has no room for the request: retry later (HTTP 503 + Retry-After)."""

    code = "queue_full"

    def __init__(self, model: str, in_use: int, capacity: int, wanted: int):
        super().__init__(
            f"model {model} is overloaded: {in_use} of {capacity} queue slots in use, the request needs {wanted}; retry later"
        )


class Reloaded(ServingError):
    """The version was unloaded (replaced by a reload) before the frames reached its queue: route them again."""

    code = "reloaded"

    def __init__(self, model: str):
        super().__init__(f"model {model} was just replaced by a reload; retry")


class BadFrame(ServingError):
    """A frame that cannot be decoded or preprocessed (or no frames at all); names the frame when there are several."""

    code = "bad_frame"

    def __init__(self, message: str, index: int | None = None, code: str | None = None):
        super().__init__(f"frame {index}: {message}" if index is not None else message, code)
        self.index = index


class NotServed(ServingError):
    """No loaded version answers this sensor or model now. ``reason`` says why, and decides the answer:

    ``unknown`` (no such sensor or model), ``invalid`` (a malformed name), ``unresolvable`` (its reference points at
    something the store does not have: an alias at a removed version, a removed model), ``not_served`` (a version in
    the store nothing serves), ``loading`` and ``failed`` (its version is loading, or failed to load: retry later).
    """

    REASONS = ("unknown", "invalid", "unresolvable", "not_served", "loading", "failed")

    def __init__(self, reason: str, message: str):
        if reason not in self.REASONS:
            raise ValueError(f"unknown NotServed reason {reason!r}")
        code = {"failed": "model_failed", "unknown": "not_found", "invalid": "invalid_reference"}.get(reason, reason)
        super().__init__(message, code)
        self.reason = reason

    @property
    def retryable(self) -> bool:
        return self.reason in ("loading", "failed")
