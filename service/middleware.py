"""Pure-ASGI middleware: request body limits, load shedding at the door, request metrics, and the last-resort JSON 500.

Body limits are enforced before the body is read: a ``Content-Length`` over the limit is answered 413 at once, and a
body without one (chunked) is counted as it streams and cut off at the limit, so an oversized upload never sits in
memory or on disk.
"""

from __future__ import annotations

import json
import re
import time
import uuid

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import error_body
from service.logs import get_logger
from service.metrics import Metrics
from service.settings import Settings

log = get_logger("http")

_UPLOAD_PATH = re.compile(r"^/v1/models/[^/]+/versions/?$")
# Inference endpoints and the route templates their metrics are labelled with.
_INFERENCE_PATHS = (
    (re.compile(r"^/v1/predict/?$"), "/v1/predict"),
    (re.compile(r"^/v2/models/[^/]+/infer/?$"), "/v2/models/{name}/infer"),
    (re.compile(r"^/v2/models/[^/]+/versions/[^/]+/infer/?$"), "/v2/models/{name}/versions/{version}/infer"),
)


class BodyTooLarge(HTTPException):
    def __init__(self, limit: int):
        super().__init__(413, f"request body exceeds the limit of {limit} bytes")


async def _send_json(send: Send, status: int, body: dict, headers: list | None = None) -> None:
    payload = json.dumps(body).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(payload)).encode())]
            + (headers or []),
        }
    )
    await send({"type": "http.response.body", "body": payload})


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp, settings: Settings):
        self.app = app
        self.settings = settings

    def limit_for(self, scope: Scope) -> int:
        if scope.get("method") == "POST" and _UPLOAD_PATH.match(scope.get("path", "")):
            return self.settings.max_upload_bytes
        return self.settings.max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope)
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                if not value.strip().isdigit():
                    await _send_json(send, 400, error_body(400, "Content-Length is not a number", "bad_request"))
                    return
                if int(value) > limit:
                    await _send_json(
                        send,
                        413,
                        error_body(413, f"request body is {int(value)} bytes; the limit is {limit}", "too_large"),
                        [(b"connection", b"close")],
                    )
                    return
        received = 0

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit)
            return message

        await self.app(scope, limited_receive, send)


class AdmissionMiddleware:
    """Sheds inference requests before their bodies are read once ``max_inflight_requests`` are in flight.

    The batch queue already bounds the frames waiting for a model, but a request only reaches it after its body
    was received, parsed and decoded; under a flood of concurrent requests that work, spent on requests the queue
    then refuses, keeps the event loop busy. Refusing at the door costs only the headers: 503 with ``Retry-After``,
    and uvicorn discards the unread body without keeping it. (Requests the event loop has not read yet still wait
    their turn: see docs/reliability.md, overload.)
    """

    def __init__(self, app: ASGIApp, settings: Settings, metrics: Metrics):
        self.app = app
        self.settings = settings
        self.metrics = metrics
        self.inflight = 0

    @staticmethod
    def endpoint(scope: Scope) -> str | None:
        if scope["type"] != "http" or scope.get("method") != "POST":
            return None
        path = scope.get("path", "")
        return next((template for pattern, template in _INFERENCE_PATHS if pattern.match(path)), None)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        endpoint = self.endpoint(scope)
        if endpoint is None:
            await self.app(scope, receive, send)
            return
        limit = self.settings.max_inflight_requests
        if self.inflight >= limit:
            scope["tactile.endpoint"] = endpoint
            self.metrics.shed.labels(endpoint).inc()
            retry = self.settings.retry_after_s
            message = f"the service is overloaded: {self.inflight} inference requests in flight, the limit; retry in {retry} s"
            await _send_json(send, 503, error_body(503, message, "overloaded"), [(b"retry-after", str(retry).encode())])
            return
        self.inflight += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.inflight -= 1


class MetricsMiddleware:
    """Counts and times every HTTP request per endpoint template and model; turns a crash into a JSON 500."""

    def __init__(self, app: ASGIApp, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = {"code": 500, "started": False}

        async def tracking_send(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
                status["started"] = True
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except Exception:
            incident = uuid.uuid4().hex[:12]
            log.exception(
                "unhandled error", extra={"incident": incident, "method": scope.get("method"), "path": scope.get("path")}
            )
            status["code"] = 500
            if not status["started"]:
                await _send_json(
                    send,
                    500,
                    error_body(500, f"internal error (incident {incident}); the service keeps running", "internal_error"),
                )
        finally:
            route = scope.get("route")
            endpoint = getattr(route, "path", None) or scope.get("tactile.endpoint") or "unmatched"
            model = scope.get("tactile.model", "")
            if endpoint != "/metrics":
                self.metrics.requests.labels(endpoint, model, str(status["code"])).inc()
                self.metrics.latency.labels(endpoint, model).observe(time.perf_counter() - t0)
