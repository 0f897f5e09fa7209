"""Pure-ASGI middleware: route matching, the Host/Origin allowlist, stream socket limits, request body limits and
timeouts, load shedding at the door, request metrics, and the last-resort JSON 500.

Body limits are enforced before the body is read: a ``Content-Length`` over the limit is answered 413 at once, and a
body without one (chunked) is counted as it streams and cut off at the limit, so an oversized upload never sits in
memory or on disk.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import os
import socket
import time
import uuid
from urllib.parse import urlsplit

from starlette.exceptions import HTTPException
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import error_body
from service.logs import get_logger
from service.metrics import Metrics
from service.settings import Settings

log = get_logger("http")

# The routes whose requests are inference (admission, the in-flight body budget) and checkpoint uploads (their own
# body limit), by the templates the routers declare; the request is matched against the app's own routes.
INFERENCE_ROUTES = frozenset({"/v1/predict", "/v2/models/{name}/infer", "/v2/models/{name}/versions/{version}/infer"})
UPLOAD_ROUTES = frozenset({"/v1/models/{name}/versions"})
_LOOPBACK = frozenset({"localhost", "127.0.0.1", "::1"})


def route_path(scope: Scope) -> str | None:
    """The template of the route the request matched (``scope["route"]``, set by RouteMatchMiddleware and FastAPI)."""
    return getattr(scope.get("route"), "path", None)


class BodyTooLarge(HTTPException):
    def __init__(self, limit: int):
        super().__init__(413, f"request body exceeds the limit of {limit} bytes")


class BodyTimeout(HTTPException):
    """A request body that stopped arriving, or arrives below the minimum rate: 408, and the connection is closed."""

    def __init__(self, message: str):
        super().__init__(408, message, headers={"Connection": "close"})


class BodyBudgetExceeded(HTTPException):
    """A chunked inference body that grew past the in-flight body budget while it arrived."""

    def __init__(self, message: str, retry_after_s: int):
        super().__init__(503, message, headers={"Retry-After": str(retry_after_s), "Connection": "close"})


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


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            return int(value) if value.strip().isdigit() else -1
    return None


def leaf_routes(routes) -> list:
    """The endpoint routes under ``routes``, descending into included routers (FastAPI keeps an included router as
    one route holding the router; this app includes its routers without a prefix, so their routes' own paths are
    the paths served)."""
    out = []
    for route in routes:
        inner = getattr(route, "original_router", None)
        if inner is not None:
            prefix = getattr(getattr(route, "include_context", None), "prefix", "")
            if prefix:
                raise ValueError(
                    f"router included with prefix {prefix!r}: RouteMatchMiddleware matches unprefixed paths"
                )
            out.extend(leaf_routes(inner.routes))
        else:
            out.append(route)
    return out


class RouteMatchMiddleware:
    """Finds the route a request will reach, once, before the other middleware run: ``scope["route"]``, the same
    key (and route object) FastAPI's router sets, so admission, body limits and metrics all go by the route
    template."""

    def __init__(self, app: ASGIApp, router):
        self.app = app
        self.router = router
        self._routes: list | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] in ("http", "websocket") and "route" not in scope:
            if self._routes is None:  # built at the first request: every router is included by then
                self._routes = leaf_routes(self.router.routes)
            for route in self._routes:
                match, _ = route.matches(scope)
                if match == Match.FULL:
                    scope["route"] = route
                    break
        await self.app(scope, receive, send)


class HostOriginMiddleware:
    """DNS-rebinding guard for HTTP and WebSocket: the ``Host`` a request names and the ``Origin`` a socket comes
    from must be allowed (``TACTILE_ALLOWED_HOSTS``, ``TACTILE_ALLOWED_ORIGINS``).

    Unset, a connection that arrived on a loopback address is served only under a loopback name, and streams only
    without an Origin or from a loopback one: a page whose name resolves to 127.0.0.1 reaches the service through
    the browser with its own name as Host and Origin, and is refused. A refused request gets 421 ``host_not_allowed``;
    a refused socket is closed before its handshake completes (HTTP 403).
    """

    def __init__(self, app: ASGIApp, settings: Settings):
        self.app = app
        self.hosts = self._names(settings.allowed_hosts)
        self.origins = self._names(settings.allowed_origins)

    @staticmethod
    def _names(values) -> frozenset[str] | None:
        if values is None:
            return None
        if "*" in values:
            return frozenset({"*"})
        return frozenset(v.strip().lower().strip("[]") for v in values)

    @staticmethod
    def _on_loopback(scope: Scope) -> bool:
        server = scope.get("server")
        if not server:
            return False
        try:
            return ipaddress.ip_address(server[0]).is_loopback
        except ValueError:
            return False

    @staticmethod
    def _host_name(value: str) -> str:
        value = value.strip().lower()
        if value.startswith("["):
            return value[1:].split("]", 1)[0]
        return value.rsplit(":", 1)[0] if value.count(":") == 1 else value

    def _allowed(self, name: str | None, allowed: frozenset[str] | None, scope: Scope) -> bool:
        if allowed is None:
            return not self._on_loopback(scope) or name in _LOOPBACK
        return "*" in allowed or name in allowed

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = {k: v for k, v in scope.get("headers", ())}
        host = headers.get(b"host", b"").decode("latin-1")
        host_ok = self._allowed(self._host_name(host), self.hosts, scope)
        origin_ok = True
        if scope["type"] == "websocket" and b"origin" in headers:
            origin = headers[b"origin"].decode("latin-1")
            try:
                origin_host = (urlsplit(origin).hostname or "").lower()
            except ValueError:
                origin_host = ""
            origin_ok = self._allowed(origin_host, self.origins, scope)
        if host_ok and origin_ok:
            await self.app(scope, receive, send)
            return
        what = f"Host {host!r}" if not host_ok else "this Origin"
        log.warning("refused by host/origin allowlist", extra={"host": host[:100], "type": scope["type"]})
        if scope["type"] == "websocket":
            await receive()  # websocket.connect
            await send({"type": "websocket.close", "code": 1008, "reason": f"{what} is not allowed"})
            return
        await _send_json(
            send,
            421,
            error_body(
                421,
                f"{what} is not served here (TACTILE_ALLOWED_HOSTS; a loopback connection must name localhost, "
                "127.0.0.1 or [::1])",
                "host_not_allowed",
            ),
        )


class WebSocketLimitMiddleware:
    """At most ``ws_max_connections`` stream sockets open, and ``ws_max_connections_per_client`` per client address.
    A socket beyond is accepted and closed at once with 1013 (try again later) and a reason naming the limit, so the
    client library reports why; it never reaches the stream handler."""

    CLOSE_TRY_AGAIN_LATER = 1013

    def __init__(self, app: ASGIApp, settings: Settings, metrics: Metrics):
        self.app = app
        self.settings = settings
        self.metrics = metrics
        self.total = 0
        self.per_client: dict[str, int] = {}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "websocket":
            await self.app(scope, receive, send)
            return
        client = (scope.get("client") or ("?", 0))[0]
        s = self.settings
        reason = None
        if self.total >= s.ws_max_connections:
            reason = f"{self.total} stream sockets open, the limit (TACTILE_WS_MAX_CONNECTIONS)"
            kind = "ws_total"
        elif self.per_client.get(client, 0) >= s.ws_max_connections_per_client:
            reason = (
                f"{self.per_client[client]} stream sockets open from {client}, the per-client limit "
                "(TACTILE_WS_MAX_CONNECTIONS_PER_CLIENT)"
            )
            kind = "ws_per_client"
        if reason is not None:
            self.metrics.refused.labels(kind).inc()
            message = await receive()
            if message["type"] == "websocket.connect":
                await send({"type": "websocket.accept"})
                await send({"type": "websocket.close", "code": self.CLOSE_TRY_AGAIN_LATER, "reason": reason[:120]})
            return
        self.total += 1
        self.per_client[client] = self.per_client.get(client, 0) + 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.total -= 1
            left = self.per_client[client] - 1
            if left:
                self.per_client[client] = left
            else:
                del self.per_client[client]


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp, settings: Settings):
        self.app = app
        self.settings = settings

    def limit_for(self, scope: Scope) -> int:
        if scope.get("method") == "POST" and route_path(scope) in UPLOAD_ROUTES:
            return self.settings.max_upload_bytes
        return self.settings.max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope)
        length = _content_length(scope)
        if length == -1:
            await _send_json(send, 400, error_body(400, "Content-Length is not a number", "bad_request"))
            return
        if length is not None and length > limit:
            await _send_json(
                send,
                413,
                error_body(413, f"request body is {length} bytes; the limit is {limit}", "too_large"),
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


class BodyTimeoutMiddleware:
    """Every request body must keep arriving: the next piece within ``body_timeout_s``, and on average at least
    ``body_min_rate_bytes_s`` after the first ``body_timeout_s``. Otherwise the handler's read raises
    :class:`BodyTimeout` (408, ``Connection: close``), the handler ends and frees whatever it held (an admission
    slot, its share of the in-flight body budget). Without it, 64 sockets that sent a predict's headers and one byte
    held every admission slot for as long as they stayed open."""

    def __init__(self, app: ASGIApp, settings: Settings):
        self.app = app
        self.settings = settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        gap = self.settings.body_timeout_s
        rate = self.settings.body_min_rate_bytes_s
        started: float | None = None
        received = 0
        done = False

        async def timed_receive() -> Message:
            nonlocal started, received, done
            if done:
                return await receive()  # the body is complete: what follows is the disconnect, which may take long
            now = time.monotonic()
            if started is None:
                started = now
            wait = gap
            if rate > 0:
                wait = min(wait, started + gap + received / rate - now)
            try:
                async with asyncio.timeout(max(wait, 0.0)):
                    message = await receive()
            except TimeoutError:
                raise BodyTimeout(
                    f"the request body stopped arriving ({received} bytes in {now - started + max(wait, 0):.1f} s; "
                    f"a body must keep coming within {gap:g} s and at {rate:g} bytes/s on average: TACTILE_BODY_TIMEOUT_S, "
                    "TACTILE_BODY_MIN_RATE_BYTES_S)"
                ) from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                done = not message.get("more_body", False)
            else:
                done = True
            return message

        await self.app(scope, timed_receive, send)


class BodyBudget:
    """Bytes of inference bodies in flight in the whole process (``max_inflight_body_bytes``).

    ``try_acquire(n)`` takes ``n`` bytes if they fit and says whether they did; ``release(n)`` gives them back. The
    HTTP inference routes take their ``Content-Length`` at the door (AdmissionMiddleware); anything else that holds
    frame bytes (a stream's pending frames) can take its share from the same budget (``app.state.body_budget``)."""

    def __init__(self, limit: int):
        self.limit = limit
        self.used = 0

    def try_acquire(self, n: int) -> bool:
        if n > 0 and self.used + n > self.limit:
            return False
        self.used += n
        return True

    def release(self, n: int) -> None:
        self.used = max(0, self.used - n)


class AdmissionMiddleware:
    """Sheds inference requests before their bodies are read once ``max_inflight_requests`` are in flight (or
    ``max_inflight_requests_per_client`` from the request's client address), or once their bodies would take the
    in-flight body bytes past ``max_inflight_body_bytes``.

    The batch queue already bounds the frames waiting for a model, but a request only reaches it after its body
    was received, parsed and decoded; under a flood of concurrent requests that work, spent on requests the queue
    then refuses, keeps the event loop busy. Refusing at the door costs only the headers: 503 with ``Retry-After``,
    and uvicorn discards the unread body without keeping it. (Requests the event loop has not read yet still wait
    their turn: see docs/reliability.md, overload.) A chunked body, whose size is not known at the door, takes its
    bytes from the budget as they arrive and is cut off with 503 when they do not fit.
    """

    def __init__(self, app: ASGIApp, settings: Settings, metrics: Metrics, budget: BodyBudget):
        self.app = app
        self.settings = settings
        self.metrics = metrics
        self.budget = budget
        self.inflight = 0
        self.per_client: dict[str, int] = {}

    @staticmethod
    def endpoint(scope: Scope) -> str | None:
        if scope["type"] != "http" or scope.get("method") != "POST":
            return None
        path = route_path(scope)
        return path if path in INFERENCE_ROUTES else None

    async def _shed(self, send: Send, endpoint: str, message: str) -> None:
        self.metrics.shed.labels(endpoint).inc()
        retry = self.settings.retry_after_s
        await _send_json(
            send,
            503,
            error_body(503, f"{message}; retry in {retry} s", "overloaded"),
            [(b"retry-after", str(retry).encode()), (b"connection", b"close")],
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        endpoint = self.endpoint(scope)
        if endpoint is None:
            await self.app(scope, receive, send)
            return
        limit = self.settings.max_inflight_requests
        if self.inflight >= limit:
            await self._shed(
                send, endpoint, f"the service is overloaded: {self.inflight} inference requests in flight, the limit"
            )
            return
        client = (scope.get("client") or ("?", 0))[0]
        mine = self.per_client.get(client, 0)
        if mine >= self.settings.max_inflight_requests_per_client:
            await self._shed(
                send,
                endpoint,
                f"the service is overloaded: {mine} inference requests from {client} in "
                "flight, the per-client limit (TACTILE_MAX_INFLIGHT_REQUESTS_PER_CLIENT)",
            )
            return
        length = _content_length(scope)
        held = max(length or 0, 0)
        if not self.budget.try_acquire(held):
            await self._shed(
                send,
                endpoint,
                f"the service is overloaded: {self.budget.used} bytes of inference bodies in flight; "
                f"this one's {held} would pass the limit of {self.budget.limit} (TACTILE_MAX_INFLIGHT_BODY_BYTES)",
            )
            return
        budget = self.budget
        retry = self.settings.retry_after_s

        async def counted_receive() -> Message:
            nonlocal held
            message = await receive()
            if length is None and message["type"] == "http.request":
                n = len(message.get("body", b""))
                if not budget.try_acquire(n):
                    raise BodyBudgetExceeded(
                        f"the service is overloaded: {budget.used} bytes of inference bodies in flight, the limit "
                        f"(TACTILE_MAX_INFLIGHT_BODY_BYTES); retry in {retry} s",
                        retry,
                    )
                held += n
            return message

        self.inflight += 1
        self.per_client[client] = mine + 1
        try:
            await self.app(scope, counted_receive, send)
        finally:
            self.inflight -= 1
            left = self.per_client[client] - 1
            if left:
                self.per_client[client] = left
            else:
                del self.per_client[client]
            budget.release(held)


def process_replica_id() -> str:
    """This process's replica id when it is not a Ray Serve replica: ``hostname:pid``, stable for its lifetime."""
    return f"{socket.gethostname()}:{os.getpid()}"


REPLICA_HEADER = b"x-tactile-replica"


def replica_header(replica: str) -> tuple[bytes, bytes]:
    """The ``x-tactile-replica`` header naming ``replica``: on HTTP responses, a stream's handshake and the raw
    answers the connection guard writes before the app sees a request."""
    return REPLICA_HEADER, replica.encode("latin-1", "replace")


class ReplicaHeaderMiddleware:
    """Every HTTP response says which replica answered (``x-tactile-replica``), so operators and tests behind a load
    balancer or Ray Serve's proxy can see how requests spread. Outermost, so the last-resort 500 carries it too."""

    def __init__(self, app: ASGIApp, replica: str):
        self.app = app
        self.header = replica_header(replica)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_replica(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", ()), self.header]}
            await send(message)

        await self.app(scope, receive, send_with_replica)


class MetricsMiddleware:
    """Counts and times every HTTP request per route template, method and status; turns a crash into a JSON 500."""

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
                "unhandled error",
                extra={"incident": incident, "method": scope.get("method"), "path": scope.get("path")},
            )
            status["code"] = 500
            if not status["started"]:
                await _send_json(
                    send,
                    500,
                    error_body(
                        500, f"internal error (incident {incident}); the service keeps running", "internal_error"
                    ),
                )
        finally:
            # Labelled by the matched route's template, the method and the status; a request no route matched is
            # "unmatched" (so a scan of random paths adds one series, not one per path).
            endpoint = route_path(scope) or "unmatched"
            if endpoint != "/metrics":
                self.metrics.answered(endpoint, scope.get("method", ""), status["code"], time.perf_counter() - t0)
