"""``GET /ui``: the live view, a page served by the service itself (plain HTML, CSS and JavaScript in
``service/ui/static``, uPlot vendored beside them; no build step).

The page watches ``WS /v1/watch`` (service/routers/watch.py) and polls the JSON endpoints the service already has
(``/v1/models``, ``/v1/sensors``) plus ``/ui/calibrations``, every calibration job in one list. ``/ui/config`` tells
the page the watch's rate bounds and whether it must ask for the API key (``TACTILE_UI_REQUIRE_KEY``).
"""

from __future__ import annotations

import asyncio
from pathlib import Path

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse, Response

import tactile
from service.auth import check_api_key
from service.deps import SettingsDep
from service.errors import ApiError
from service.routers.calibrations import CalibrationJob
from service.routers.calibrations import _job as calibration_job

router = APIRouter(tags=["live view"])

STATIC = Path(__file__).resolve().parent.parent / "ui" / "static"
_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".txt": "text/plain; charset=utf-8",
}
# The files the page may load, by name: nothing else under the package is reachable (no path is ever joined).
FILES = {p.name: p for p in sorted(STATIC.iterdir()) if p.is_file() and p.suffix in _TYPES} if STATIC.is_dir() else {}
# The page loads only its own files, draws thumbnails from data: URLs and talks to this service alone.
_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data:; "
        "connect-src 'self' ws: wss:; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
    ),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}
CALIBRATIONS_MAX = 200


def _file(name: str) -> FileResponse:
    path = FILES.get(name)
    if path is None:
        raise ApiError(404, f"no such file of the live view: {name!r}", code="not_found")
    return FileResponse(path, media_type=_TYPES[path.suffix], headers=_HEADERS)


def _require_key_if_set(request: Request, settings) -> None:
    if settings.ui_require_key:
        check_api_key(request, settings.api_key.get_secret_value() if settings.api_key is not None else None)


@router.get("/ui", include_in_schema=False)
async def page() -> FileResponse:
    return _file("index.html")


@router.get("/ui/static/{name}", include_in_schema=False)
async def static(name: str) -> FileResponse:
    return _file(name)


@router.get("/ui/config")
async def config(settings: SettingsDep) -> dict:
    """What the live view needs to know before it connects: whether to ask for the API key, the rate bounds."""
    return {
        "service_version": tactile.__version__,
        "require_key": settings.ui_require_key,
        "watch_max_hz": settings.watch_max_hz,
        "watch_thumbnail_hz": settings.watch_thumbnail_hz,
        "watch_thumbnail_px": settings.watch_thumbnail_px,
    }


@router.get("/ui/calibrations", response_model=list[CalibrationJob])
async def calibrations(
    request: Request,
    response: Response,
    settings: SettingsDep,
    limit: int = Query(50, ge=1, le=CALIBRATIONS_MAX, description="jobs to list"),
) -> list[CalibrationJob]:
    """Calibration jobs of every sensor, queued and running first, then the most recently created, with the fields
    of ``GET /v1/calibrations/{id}``; ``X-Total-Count`` is the number of jobs. Needs the API key when
    ``TACTILE_UI_REQUIRE_KEY`` is set."""
    _require_key_if_set(request, settings)
    records = await asyncio.to_thread(request.app.state.calibrations.jobs.list)
    active = [r for r in records if r.get("status") in ("queued", "running")]
    done = sorted(
        (r for r in records if r.get("status") not in ("queued", "running")),
        key=lambda r: r.get("created") or "",
        reverse=True,
    )
    response.headers["X-Total-Count"] = str(len(records))
    return [calibration_job(r) for r in (active + done)[:limit]]
