"""``tactile-serve [--host H] [--port P] [--store DIR]``: the service under uvicorn (one worker).

``tactile-serve --ray [--replicas N|auto] [--address RAY_ADDRESS]``: the same app as a Ray Serve application
(service/ray_serve.py; needs the ``ray`` extra, imported only then)."""

from __future__ import annotations

import argparse
import json
import sys

from pydantic import ValidationError


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="tactile-serve",
        description="Serve tactile models from the store over HTTP and WebSocket. Every setting also reads its "
        "TACTILE_* environment variable (see docs/service.md).",
    )
    parser.add_argument("--host", help="interface to listen on (TACTILE_HOST, default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="port (TACTILE_PORT, default 8000)")
    parser.add_argument("--store", help="model store directory (TACTILE_STORE, default ~/.local/share/tactile/store)")
    parser.add_argument("--log-level", help="log level (TACTILE_LOG_LEVEL, default INFO)")
    ray = parser.add_argument_group("Ray Serve (pip install -e '.[ray]'; see docs/scale-out.md)")
    ray.add_argument("--ray", action="store_true", help="deploy the app on Ray Serve instead of one uvicorn")
    ray.add_argument(
        "--replicas", default="1", help="replicas (a number, or 'auto' for the autoscaling defaults); default 1"
    )
    ray.add_argument("--address", help="Ray cluster to deploy on (auto, or HEAD:6379); default: a new local Ray")
    ray.add_argument("--replica-cpus", type=float, default=1.0, help="CPUs Ray reserves per replica (default 1)")
    args = parser.parse_args(argv)
    if not args.ray and (args.address is not None or args.replicas != "1" or args.replica_cpus != 1.0):
        parser.error("--replicas, --address and --replica-cpus need --ray")
    replicas = args.replicas
    if replicas != "auto":
        if not replicas.isdigit() or int(replicas) < 1:
            parser.error(f"--replicas must be a positive number or 'auto', not {replicas!r}")
        replicas = int(replicas)
    if args.replica_cpus <= 0:
        parser.error("--replica-cpus must be positive")

    from service.settings import Settings

    overrides = {
        k: v
        for k, v in {"host": args.host, "port": args.port, "store": args.store, "log_level": args.log_level}.items()
        if v is not None
    }
    try:
        settings = Settings(**overrides)
    except ValidationError as e:
        print(f"tactile-serve: invalid settings:\n{e}", file=sys.stderr)
        raise SystemExit(2) from None

    from model_store import ModelStore, StoreError

    try:
        ModelStore(settings.store)  # fail here, with the store's message, rather than inside uvicorn's start-up
    except StoreError as e:
        print(f"tactile-serve: {e}", file=sys.stderr)
        raise SystemExit(2) from None

    from service.logs import configure_logging

    configure_logging(settings.log_level, settings.log_json)
    if args.ray:
        try:
            from service import ray_serve
        except ImportError as e:
            print(f"tactile-serve: --ray needs Ray Serve: pip install -e '.[ray]' ({e})", file=sys.stderr)
            raise SystemExit(2) from None
        ray_serve.main(settings, replicas, args.address, args.replica_cpus)
        return

    import uvicorn

    from service.app import create_app

    uvicorn.Server(uvicorn_config(create_app(settings), settings)).run()


def uvicorn_config(app, settings):
    """The uvicorn configuration of the service (one worker; shared with the tests' live server)."""
    import uvicorn

    return uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        workers=1,
        log_config=None,
        http=guarded_protocol(settings),
        # Above our own limit, so a moderately oversized message gets our JSON error before uvicorn's 1009 close.
        ws_max_size=2 * settings.ws_max_message_bytes,
        ws_per_message_deflate=settings.ws_per_message_deflate,
        timeout_keep_alive=settings.idle_timeout_s,
        timeout_graceful_shutdown=10,
    )


def _raw_json_response(status: int, reason: bytes, body: dict, headers: list[bytes] | None = None) -> bytes:
    payload = json.dumps(body).encode()
    head = [
        b"HTTP/1.1 %d %s\r\n" % (status, reason),
        b"content-type: application/json\r\n",
        b"content-length: %d\r\n" % len(payload),
        b"connection: close\r\n",
        *(headers or []),
        b"\r\n",
    ]
    return b"".join(head) + payload


def guarded_protocol(settings):
    """uvicorn's httptools HTTP protocol with what it lacks: a request-head timeout and a connection cap.

    * A connection that has not completed a request head ``header_timeout_s`` after it opened (or after the first
      byte of a later request on it) gets 408 and is closed. uvicorn only times out idle keep-alive connections,
      so a client that sends half a request line and then nothing held its socket (and a file descriptor) forever.
    * A connection that opens while ``settings.connection_limit()`` connections (HTTP and WebSocket) are already
      open gets 503 with ``Retry-After`` and is closed at once: the process keeps descriptors for the store and
      the models instead of failing hot reloads and store reads with EMFILE.
    """
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    from service.middleware import process_replica_id, replica_header

    header_timeout = settings.header_timeout_s
    limit = settings.connection_limit()
    retry = str(settings.retry_after_s).encode()
    # These answers are written before the app sees the request; they name the replica as the app's answers do.
    replica = [b": ".join(replica_header(process_replica_id())) + b"\r\n"]
    timeout_response = _raw_json_response(
        408,
        b"Request Timeout",
        {
            "error": f"the request head did not arrive within {header_timeout:g} s (TACTILE_HEADER_TIMEOUT_S)",
            "status": 408,
            "code": "header_timeout",
        },
        replica,
    )
    full_response = _raw_json_response(
        503,
        b"Service Unavailable",
        {
            "error": f"the service has {limit} connections open, its limit (TACTILE_MAX_CONNECTIONS); retry later",
            "status": 503,
            "code": "too_many_connections",
        },
        [b"retry-after: " + retry + b"\r\n", *replica],
    )

    class GuardedHttpToolsProtocol(HttpToolsProtocol):
        _head_timer = None

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            if len(self.connections) > limit:
                self.logger.warning("connection refused: %d connections open, the limit", len(self.connections) - 1)
                transport.write(full_response)
                transport.close()
                return
            self._arm_head_timer()

        def connection_lost(self, exc) -> None:
            self._cancel_head_timer()
            super().connection_lost(exc)

        def on_message_begin(self) -> None:
            super().on_message_begin()
            if self._head_timer is None:
                self._arm_head_timer()

        def on_headers_complete(self) -> None:
            self._cancel_head_timer()
            super().on_headers_complete()

        def _arm_head_timer(self) -> None:
            self._head_timer = self.loop.call_later(header_timeout, self._head_timed_out)

        def _cancel_head_timer(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timed_out(self) -> None:
            self._head_timer = None
            if self.transport.is_closing() or (self.cycle is not None and not self.cycle.response_complete):
                return
            self.transport.write(timeout_response)
            self.transport.close()

    return GuardedHttpToolsProtocol


if __name__ == "__main__":
    main()
