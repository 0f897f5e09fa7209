"""``tactile-serve [--host H] [--port P] [--store DIR]``: the service under uvicorn (one worker)."""

from __future__ import annotations

import argparse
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
    args = parser.parse_args(argv)

    from service.settings import Settings

    overrides = {k: v for k, v in {"host": args.host, "port": args.port, "store": args.store, "log_level": args.log_level}.items() if v is not None}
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

    import uvicorn

    from service.app import create_app
    from service.logs import configure_logging

    configure_logging(settings.log_level, settings.log_json)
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
        # Above our own limit, so a moderately oversized message gets our JSON error before uvicorn's 1009 close.
        ws_max_size=2 * settings.ws_max_message_bytes,
        ws_per_message_deflate=settings.ws_per_message_deflate,
        timeout_graceful_shutdown=10,
    )


if __name__ == "__main__":
    main()
