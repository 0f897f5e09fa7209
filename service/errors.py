"""Explicit HTTP errors and the handlers that turn every failure into a JSON body.

Every error body is ``{"error": "<what is wrong>", "status": <code>, "code": "<machine name>"}`` (``error`` is the
field Open Inference Protocol clients read). Validation errors add ``details`` without echoing the offending input
(which may be a multi-megabyte base64 frame).
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from model_store.errors import (
    ConflictError,
    IntegrityError,
    InvalidReferenceError,
    NotFoundError,
    StoreError,
    StoreFullError,
)
from service.domain import BadFrame, NotServed, QueueFull, Reloaded, ServingError
from tactile.frames import FrameError


class ApiError(Exception):
    """An error with the status and message the client gets."""

    def __init__(self, status: int, message: str, code: str | None = None, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status = status
        self.message = message
        self.code = code or _DEFAULT_CODES.get(status, "error")
        self.headers = headers or {}


_DEFAULT_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "too_large",
    415: "unsupported_media_type",
    422: "invalid",
    500: "internal_error",
    503: "unavailable",
    507: "store_full",
}


def not_found(message: str) -> ApiError:
    return ApiError(404, message)


def bad_request(message: str) -> ApiError:
    return ApiError(400, message)


def too_large(message: str) -> ApiError:
    return ApiError(413, message)


def unavailable(message: str, retry_after_s: int, code: str = "unavailable") -> ApiError:
    return ApiError(503, message, code=code, headers={"Retry-After": str(retry_after_s)})


def frame_error(e: FrameError, index: int | None = None) -> ApiError:
    where = f"frame {index}: " if index is not None else ""
    return ApiError(422, f"{where}{e}", code="bad_frame")


def store_error(e: StoreError, *, upload: bool = False) -> ApiError:
    """The store's own message, with the status its error class means."""
    if isinstance(e, StoreFullError):
        return ApiError(507, str(e), code="store_full")
    if isinstance(e, InvalidReferenceError):
        return ApiError(400, str(e), code="invalid_reference")
    if isinstance(e, NotFoundError):
        return ApiError(404, str(e))
    if isinstance(e, IntegrityError):
        return ApiError(422, str(e), code="verification_failed")
    if isinstance(e, ConflictError):
        return ApiError(409, str(e))
    return ApiError(422 if upload else 400, str(e), code="store_refused")


def serving_error(e: ServingError, retry_after_s: int = 1) -> ApiError:
    """The one mapping of the serving path's domain errors to answers (HTTP status and code; a WebSocket message
    carries the same ``error`` and ``code``)."""
    retry = {"Retry-After": str(retry_after_s)}
    if isinstance(e, (QueueFull, Reloaded)):
        return ApiError(503, e.message, code=e.code, headers=retry)
    if isinstance(e, BadFrame):
        return ApiError(422, e.message, code=e.code)
    if isinstance(e, NotServed):
        status = {"unknown": 404, "not_served": 404, "invalid": 400, "unresolvable": 409}.get(e.reason, 503)
        return ApiError(status, e.message, code=e.code, headers=retry if e.retryable else None)
    return ApiError(500, e.message, code=e.code)


def stream_answer(e: Exception, retry_after_s: int = 1) -> ApiError | None:
    """What a stream frame's failure is answered with (the same as HTTP's), or None for an unexpected error
    (a bug: the stream reports ``internal_error`` for that frame and goes on)."""
    if isinstance(e, ServingError):
        return serving_error(e, retry_after_s)
    if isinstance(e, StoreError):
        return store_error(e)
    if isinstance(e, ApiError):
        return e
    if isinstance(e, FrameError):
        return ApiError(422, str(e), code="bad_frame")
    return None


def error_body(status: int, message: str, code: str, **extra) -> dict:
    return {"error": message, "status": status, "code": code, **extra}


def error_response(
    status: int, message: str, code: str | None = None, headers: dict | None = None, **extra
) -> JSONResponse:
    return JSONResponse(
        error_body(status, message, code or _DEFAULT_CODES.get(status, "error"), **extra),
        status_code=status,
        headers=headers,
    )


def _clean_validation_errors(errors) -> list[dict]:
    out = []
    for err in errors:
        out.append(
            {"loc": [str(p) for p in err.get("loc", ())], "msg": err.get("msg", ""), "type": err.get("type", "")}
        )
    return out


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError):
        extra = {"details": exc.details} if getattr(exc, "details", None) else {}
        return error_response(exc.status, exc.message, exc.code, headers=exc.headers, **extra)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and message == "Not Found":
            message = f"no such endpoint: {request.method} {request.url.path}"
        return error_response(exc.status_code, message, headers=getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        details = _clean_validation_errors(exc.errors())
        summary = "; ".join(f"{'.'.join(d['loc'])}: {d['msg']}" for d in details[:5]) or "invalid request"
        return error_response(422, f"invalid request: {summary}", "validation_error", details=details)

    @app.exception_handler(FrameError)
    async def _frame_error(request: Request, exc: FrameError):
        return error_response(422, str(exc), "bad_frame")

    @app.exception_handler(ServingError)
    async def _serving_error(request: Request, exc: ServingError):
        e = serving_error(exc, request.app.state.settings.retry_after_s)
        return error_response(e.status, e.message, e.code, headers=e.headers)

    @app.exception_handler(StoreError)
    async def _store_error(request: Request, exc: StoreError):
        e = store_error(exc)
        return error_response(e.status, e.message, e.code)
