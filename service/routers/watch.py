"""``WS /v1/watch[?sensor=ID][&thumbnails=0]``: a read-only mirror of the answers the service gives, for the live
view (``GET /ui``) and anything else that wants to watch.

Protocol (also in docs/service.md, "Live view"):

* With ``TACTILE_UI_REQUIRE_KEY`` set, the viewer shows the API key as on HTTP (``Authorization: Bearer`` or
  ``X-API-Key`` on the upgrade request) or, from a browser, which cannot set headers on a WebSocket, as its first
  text message ``{"api_key": "..."}`` within :data:`KEY_WAIT_S` (not in the URL: URLs end up in logs).
* The service sends ``{"type": "hello", ...}`` (the rate bounds), then at most ``TACTILE_WATCH_MAX_HZ`` messages a
  second ``{"type": "predictions", "t", "items": [...], "viewer_dropped"}``, one item per sensor with a new answer
  since the last message (service/watch.py lists an item's fields).
* Refusals are an ``{"type": "error", "code", "error"}`` message, then a close: 1008 for a missing or wrong key and
  an unknown sensor, 1013 (try again later) beyond ``TACTILE_WATCH_MAX_VIEWERS``.
* Whatever the viewer sends after that is read and ignored; it cannot change anything.
"""

from __future__ import annotations

import asyncio
import hmac
import json

from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect

from service.auth import presented_key
from service.deps import SettingsDep, StoreDep, TableDep
from service.logs import get_logger
from service.served import json_safe
from service.watch import Viewer

router = APIRouter(tags=["live view"])
log = get_logger("watch")

CLOSE_POLICY = 1008
CLOSE_TRY_AGAIN_LATER = 1013
KEY_WAIT_S = 10.0


class Refused(Exception):
    def __init__(self, code: str, message: str, close: int = CLOSE_POLICY):
        super().__init__(message)
        self.code, self.message, self.close = code, message, close


def _key_matches(key: str, configured: str) -> bool:
    return hmac.compare_digest(key.encode("utf-8"), configured.encode("utf-8"))


async def _authorize(ws: WebSocket, settings) -> None:
    configured = settings.api_key.get_secret_value() if settings.api_key is not None else None
    if configured is None:
        raise Refused(
            "no_api_key_configured",
            "TACTILE_UI_REQUIRE_KEY is set but the service has no TACTILE_API_KEY: no key can open the live view",
        )
    key = presented_key(ws)
    if key is None:
        try:
            async with asyncio.timeout(KEY_WAIT_S):
                message = await ws.receive()
        except TimeoutError:
            message = {}
        if message.get("type") == "websocket.disconnect":
            raise WebSocketDisconnect(message.get("code", 1000))
        try:
            sent = json.loads(message.get("text") or "null")
        except ValueError:
            sent = None
        key = sent.get("api_key") if isinstance(sent, dict) else None
        if not isinstance(key, str) or not key.strip():
            raise Refused(
                "unauthorized",
                "an API key is required (TACTILE_UI_REQUIRE_KEY): send 'Authorization: Bearer <key>' or "
                f'\'X-API-Key: <key>\', or a first message {{"api_key": "<key>"}} within {KEY_WAIT_S:g} s',
            )
        key = key.strip()
    if not _key_matches(key, configured):
        raise Refused("forbidden", "the API key is not valid")


async def _check_sensor(sensor: str, table, store) -> None:
    if sensor in table.snapshot.sensors:
        return
    # Registered a moment ago (the next reload serves it) or unknown: the store says which.
    from model_store.errors import InvalidReferenceError, NotFoundError

    try:
        record = await asyncio.to_thread(store.get_sensor, sensor)
    except (NotFoundError, InvalidReferenceError):
        record = None
    if record is None:
        raise Refused("unknown_sensor", f"unknown sensor {sensor!r}; see GET /v1/sensors")


async def _refuse(ws: WebSocket, refused: Refused) -> None:
    try:
        await ws.send_text(json.dumps({"type": "error", "code": refused.code, "error": refused.message}))
        # A close reason is at most 123 bytes.
        await ws.close(refused.close, refused.message.encode("utf-8")[:120].decode("utf-8", "ignore"))
    except (WebSocketDisconnect, RuntimeError, OSError):
        pass


def _dumps(message: dict) -> str:
    """Valid JSON: a non-finite value is null, as in every answer (the walk only when there is one, which is rare)."""
    try:
        return json.dumps(message, allow_nan=False)
    except ValueError:
        return json.dumps(json_safe(message), allow_nan=False)


async def _sender(ws: WebSocket, hub, viewer: Viewer, period: float) -> None:
    """Send ``viewer`` what is new, at most once a ``period``; blocks (on a slow viewer) only this task."""
    loop = asyncio.get_running_loop()
    next_at = 0.0
    while True:
        await viewer.wake.wait()
        delay = next_at - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)  # answers arriving meanwhile replace each other in the viewer's slots
        viewer.wake.clear()
        message = hub.take(viewer)
        if message is None:
            continue
        next_at = loop.time() + period
        try:
            await ws.send_text(_dumps(message))
        except (WebSocketDisconnect, RuntimeError, OSError):
            return  # the viewer is gone; the handler sees it go


@router.websocket("/v1/watch")
async def watch(
    websocket: WebSocket,
    settings: SettingsDep,
    table: TableDep,
    store: StoreDep,
    sensor: str | None = None,
    thumbnails: bool = True,
):
    hub = websocket.app.state.watch
    await websocket.accept()
    try:
        if settings.ui_require_key:
            await _authorize(websocket, settings)
        if len(hub.viewers) >= settings.watch_max_viewers:
            raise Refused(
                "too_many_viewers",
                f"{len(hub.viewers)} viewers are watching, the limit (TACTILE_WATCH_MAX_VIEWERS)",
                CLOSE_TRY_AGAIN_LATER,
            )
        if sensor is not None:
            await _check_sensor(sensor, table, store)
    except Refused as r:
        log.info("watch refused", extra={"code": r.code})
        await _refuse(websocket, r)
        return
    except WebSocketDisconnect:
        return
    viewer = Viewer(sensor, thumbnails and settings.watch_thumbnail_hz > 0)
    hello = {
        "type": "hello",
        "sensor": sensor,
        "max_hz": settings.watch_max_hz,
        "thumbnails": viewer.thumbnails,
        "thumbnail_hz": settings.watch_thumbnail_hz,
        "thumbnail_px": settings.watch_thumbnail_px,
    }
    try:
        await websocket.send_text(json.dumps(hello))
    except (WebSocketDisconnect, RuntimeError, OSError):
        return
    hub.add(viewer)
    sender = asyncio.create_task(_sender(websocket, hub, viewer, 1.0 / settings.watch_max_hz), name="watch-send")
    sender.add_done_callback(_report)
    try:
        # Read (and ignore) what the viewer sends, in this task, to see it go: a stalled viewer's sends block only
        # the sender task.
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
    except (WebSocketDisconnect, RuntimeError, OSError):
        return
    finally:
        hub.remove(viewer)
        sender.cancel()  # not awaited: it ends at its next step, and a cancelled handler must not wait here


def _report(task: asyncio.Task) -> None:
    if not task.cancelled() and task.exception() is not None:
        log.warning("watch sender failed", extra={"error": repr(task.exception())})
