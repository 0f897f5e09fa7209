"""The FastAPI application: ``create_app(settings)``.

Start-up returns at once (``/v2/health/live`` answers immediately); seeding an empty store and loading and warming
the served models happen in the background, and ``/v2/health/ready`` answers 503 until they are done.
"""

from __future__ import annotations

import fcntl
import os
from contextlib import asynccontextmanager

from fastapi import FastAPI

import tactile
from model_store import ModelStore
from service.calibration import CalibrationManager
from service.canary import CanaryLog
from service.errors import error_response, install_error_handlers
from service.logs import get_logger
from service.metrics import Metrics
from service.middleware import (
    AdmissionMiddleware,
    BodyBudget,
    BodyLimitMiddleware,
    BodyTimeout,
    BodyTimeoutMiddleware,
    HostOriginMiddleware,
    MetricsMiddleware,
    ReplicaHeaderMiddleware,
    RouteMatchMiddleware,
    WebSocketLimitMiddleware,
    process_replica_id,
)
from service.routers import (
    calibrations,
    canary,
    health,
    metrics,
    models,
    oip,
    predict,
    sensors,
    stream,
    ui,
    watch,
)
from service.seed import seed_store_if_empty
from service.served import FrameDecoder
from service.serving_table import ServingTable
from service.settings import Settings
from service.watch import WatchHub

log = get_logger("app")


def _seed_once(store: ModelStore, settings: Settings) -> None:
    """Seed an empty store, holding an exclusive lock of the store's own (flock on ``.seed.lock``, released by the
    kernel if this process dies): replicas starting together on one empty store (``tactile-serve --ray``) each
    seeded it, publishing the shipped checkpoint as versions 1 and 2. The second one in finds it seeded."""
    fd = os.open(store.root / ".seed.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        seed_store_if_empty(
            store, settings.default_model_dir, settings.default_model_name, shipped=settings.shipped_models
        )
    finally:
        os.close(fd)


def create_app(settings: Settings | None = None, replica: str | None = None) -> FastAPI:
    """The service's app. ``replica``: the id every response names in ``x-tactile-replica`` (and the first message of
    a stream): Ray Serve's replica id under ``tactile-serve --ray``, else ``hostname:pid``."""
    settings = settings or Settings()
    app_metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        store = ModelStore(settings.store)
        # One decoding pool for every transport and every served version (stream frames first, see workers.py).
        decoder = FrameDecoder(
            settings.preprocess_threads,
            max_side=settings.max_frame_side,
            max_bytes=settings.max_frame_bytes,
            max_pixels=settings.max_frame_pixels,
        )
        # The live view's hub (GET /ui, WS /v1/watch): every served version mirrors its answers to it while anyone
        # watches; it asks the table which answers are a sensor's canary runs, not its answers.
        hub = WatchHub(settings, app_metrics)
        table = ServingTable(store, settings, app_metrics, decoder, watch=hub)
        hub.table = table
        app.state.watch = hub
        app.state.store = store
        app.state.table = table
        app.state.decoder = decoder
        app.state.canary = CanaryLog(app_metrics)
        # Calibration jobs run in a worker process; after one ends the serving table reloads the sensor's binding.
        app.state.calibrations = CalibrationManager(store, settings, on_change=table.poke)
        log.info(
            "starting",
            extra={
                "store": str(store.root),
                "api_key_configured": settings.api_key_configured,
                "precision": settings.precision,
            },
        )
        if settings.api_key_was_stripped:
            log.warning(
                "TACTILE_API_KEY had surrounding whitespace (e.g. a trailing newline); it was removed: "
                "clients send the key without it"
            )
        if not settings.api_key_configured:
            log.warning("no TACTILE_API_KEY set: uploads, alias moves and sensor registration are disabled")
        table.start(seed=lambda: _seed_once(store, settings))
        app.state.calibrations.start()
        try:
            yield
        finally:
            await app.state.calibrations.stop()
            await app.state.canary.drain()
            await table.stop()
            decoder.close()

    app = FastAPI(
        title="tactile-serve",
        version=tactile.__version__,
        description="TacTip tactile inference: batch and streaming contact-target prediction from the model store.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.metrics = app_metrics
    app.state.replica = replica or process_replica_id()
    app.state.body_budget = BodyBudget(settings.max_inflight_body_bytes)
    install_error_handlers(app)

    @app.exception_handler(BodyTimeout)
    async def _body_timeout(request, exc: BodyTimeout):
        return error_response(408, exc.detail, "body_timeout", headers=exc.headers)

    for r in (
        health.router,
        oip.router,
        models.router,
        sensors.router,
        calibrations.router,
        canary.router,
        predict.router,
        stream.router,
        watch.router,
        ui.router,
        metrics.router,
    ):
        app.include_router(r)
    # Outermost last. From the outside in: the replica header; metrics and the last-resort 500; the route match every inner layer goes
    # by; stream socket limits; the body size limit (a body that can never fit is 413, whatever the load); load
    # shedding at the door (requests in flight, body bytes in flight); the body timeouts; the Host/Origin
    # allowlist (after the door's refusals, which depend on no name and show nothing); the routes.
    app.add_middleware(HostOriginMiddleware, settings=settings)
    app.add_middleware(BodyTimeoutMiddleware, settings=settings)
    app.add_middleware(AdmissionMiddleware, settings=settings, metrics=app_metrics, budget=app.state.body_budget)
    app.add_middleware(BodyLimitMiddleware, settings=settings)
    app.add_middleware(WebSocketLimitMiddleware, settings=settings, metrics=app_metrics)
    app.add_middleware(RouteMatchMiddleware, router=app.router)
    app.add_middleware(MetricsMiddleware, metrics=app_metrics)
    app.add_middleware(ReplicaHeaderMiddleware, replica=app.state.replica)
    return app
