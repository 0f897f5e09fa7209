"""API-key check for the mutating endpoints (checkpoint upload, alias moves, sensor register/delete).

The key comes as ``Authorization: Bearer <key>`` or ``X-API-Key: <key>`` and is compared in constant time. Without a
key: 401; with a wrong one: 403. When the service has no key configured the mutating endpoints refuse (403) and say
how to set one, rather than run open. Keys are never logged and never echoed in an error.
"""

from __future__ import annotations

import hmac

from fastapi import Request

from service.errors import ApiError


def presented_key(request: Request) -> str | None:
    auth = request.headers.get("authorization")
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
    key = request.headers.get("x-api-key")
    if key is not None and key.strip():
        return key.strip()
    return None


def check_api_key(request: Request, configured: str | None) -> None:
    if configured is None:
        raise ApiError(
            403,
            "this endpoint changes the store and is disabled because the service has no API key: "
            "start it with TACTILE_API_KEY=<secret> and send the key as 'Authorization: Bearer <secret>' or 'X-API-Key: <secret>'",
            code="no_api_key_configured",
        )
    key = presented_key(request)
    if key is None:
        raise ApiError(
            401,
            "an API key is required: send 'Authorization: Bearer <key>' or 'X-API-Key: <key>'",
            code="unauthorized",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if not hmac.compare_digest(key.encode("utf-8"), configured.encode("utf-8")):
        raise ApiError(403, "the API key is not valid", code="forbidden")


def key_is_valid(request, configured: str | None) -> bool:
    """Whether the request carries the configured key (reads that show more to a key holder; never raises)."""
    if configured is None:
        return False
    key = presented_key(request)
    return key is not None and hmac.compare_digest(key.encode("utf-8"), configured.encode("utf-8"))
