"""``tactile-serve --ray``: the same app (``service.app.create_app``: routes, settings, batcher, serving table, store)
as a Ray Serve application, one copy of it in every replica behind Ray's HTTP proxy.

Imported only on that path and by Ray itself (``serve deploy docker/ray-serve.yaml`` names :func:`build`); the plain
``tactile-serve`` never imports ray, which stays the optional extra ``pip install -e ".[ray]"``.

* Each replica runs the app's lifespan (store, serving table, decoder pool, batchers, calibration manager) inside its
  own actor process; every replica reads the one store (a shared filesystem path), so hot reload, sensor
  registration and calibration results reach all of them within ``TACTILE_RELOAD_POLL_S``.
* Settings reach the replicas explicitly: the fields the driver was given (flags and ``TACTILE_*``) are passed to
  the deployment, and a replica reads its own environment for the rest.
* Replica id: ``serve.get_replica_context().replica_id.unique_id``, in ``x-tactile-replica`` and the first message of
  every stream.
* Health: Ray calls :meth:`TactileReplica.check_health` every ``health_check_period_s``; it goes by the same
  readiness as ``/v2/health/ready``. The first call (Ray's start-up check, before the replica takes traffic) waits
  for the first load, so the proxy never routes to a replica that is still loading.
* A stream socket is pinned to its replica by being one connection. When the replica dies the proxy would end the
  socket without a close frame; :class:`ReplicaLossMiddleware`, installed in the proxy, closes it with 1012
  (service restart) and a reason, and the client reconnects (to another replica or the restarted one).
"""

from __future__ import annotations

import asyncio
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

from ray import serve

APP_NAME = "tactile"
DEPLOYMENT = "tactile"
# The proxy runs this (an import path Ray reads from the environment of the proxy's process): set it on every node
# of a cluster deployed with `serve deploy` (docker/compose.ray.yaml does); `tactile-serve --ray` passes the same
# middleware to serve.start itself.
PROXY_CALLBACK = "service.ray_serve:proxy_middlewares"
CLOSE_REPLICA_LOST = 1012  # RFC 6455 "service restart": the client may reconnect at once

# What Ray counts per replica is ongoing requests: an HTTP request until it is answered, a stream socket for its
# whole life. The proxy sends a replica no more than max_ongoing_requests at once (Ray's default, 5, would cap a
# replica at five fingertip sockets); the service's own limits (TACTILE_MAX_INFLIGHT_REQUESTS 64,
# TACTILE_WS_MAX_CONNECTIONS 256) shed beyond that with 503s that say why.
MAX_ONGOING_REQUESTS = 128
# Autoscaling (`--replicas auto`, and docker/ray-serve.yaml), for the default CNN: one replica serves ~500-650
# frames/s on a two-core machine, i.e. two 60 Hz hands, or about 4 closed-loop HTTP clients of 32-frame batches
# before its queue grows; so 4 ongoing requests a replica. Scale up after 10 s above target, down after 120 s below
# (a replica takes several seconds to load and warm its models). ViT-B serves ~16 frames/s a machine: set
# target_ongoing_requests to 1 and upscale_delay_s lower, and max_replicas to the nodes there are.
AUTOSCALING = {
    "min_replicas": 1,
    "max_replicas": 4,
    "target_ongoing_requests": 4,
    "upscale_delay_s": 10.0,
    "downscale_delay_s": 120.0,
}
HEALTH_CHECK_PERIOD_S = 2.0
HEALTH_CHECK_TIMEOUT_S = 10.0
# The first health check waits this long at most for the replica's first load (seeding, loading, warming).
STARTUP_TIMEOUT_S = 600.0


def settings_fields(settings) -> dict[str, Any]:
    """The settings that were given (flags, ``TACTILE_*``), as plain values a replica rebuilds ``Settings`` from."""
    from pydantic import SecretStr

    out: dict[str, Any] = {}
    for name in sorted(settings.model_fields_set):
        value = getattr(settings, name)
        if isinstance(value, SecretStr):
            value = value.get_secret_value()
        elif isinstance(value, Path):
            value = str(value)
        elif isinstance(value, dict):
            value = {k: str(v) if isinstance(v, Path) else v for k, v in value.items()}
        elif isinstance(value, tuple):
            value = list(value)
        out[name] = value
    return out


@serve.deployment(
    name=DEPLOYMENT,
    max_ongoing_requests=MAX_ONGOING_REQUESTS,
    health_check_period_s=HEALTH_CHECK_PERIOD_S,
    health_check_timeout_s=HEALTH_CHECK_TIMEOUT_S,
    graceful_shutdown_timeout_s=10.0,
    ray_actor_options={"num_cpus": 1},
)
@serve.ingress()
class TactileReplica:
    """One replica: ``create_app(Settings(**fields), replica=<Ray's replica id>)``, with its lifespan."""

    def __init__(self, settings: dict[str, Any] | None = None, startup_timeout_s: float = STARTUP_TIMEOUT_S):
        self._fields = dict(settings or {})
        self._startup_timeout_s = startup_timeout_s
        self._app = None
        self._started = False

    def __serve_build_asgi_app__(self):
        from service.app import create_app
        from service.logs import configure_logging
        from service.settings import Settings

        settings = Settings(**self._fields)
        configure_logging(settings.log_level, settings.log_json)
        self.replica = serve.get_replica_context().replica_id.unique_id
        self._app = create_app(settings, replica=self.replica)
        return self._app

    async def check_health(self) -> None:
        """Raise unless this replica is ready (the readiness of its own ``/v2/health/ready``): Ray then stops
        routing to it and replaces it. The first call waits for the first load."""
        from service.routers.health import readiness

        table = getattr(self._app.state, "table", None) if self._app is not None else None
        if table is None:
            raise RuntimeError("the app's lifespan has not started")
        if not self._started:
            deadline = time.monotonic() + self._startup_timeout_s
            while table.ready_after_s is None and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            self._started = True
        body = readiness(table)
        if not body.ready:
            raise RuntimeError(
                f"replica {self.replica} not ready: loading {body.loading}, failed {body.failed}, error {body.error}"
            )


def deployment_options(replicas: int | str = 1, replica_cpus: float = 1.0) -> dict[str, Any]:
    """``num_replicas`` or, for ``"auto"``, :data:`AUTOSCALING`; the CPUs Ray reserves per replica."""
    opts: dict[str, Any] = {"ray_actor_options": {"num_cpus": replica_cpus}}
    if replicas == "auto":
        opts["autoscaling_config"] = dict(AUTOSCALING)
    else:
        opts["num_replicas"] = int(replicas)
    return opts


def application(
    settings_or_fields, replicas: int | str = 1, replica_cpus: float = 1.0, startup_timeout_s: float = STARTUP_TIMEOUT_S
):
    """The bound Ray Serve application of the service."""
    fields = settings_or_fields if isinstance(settings_or_fields, dict) else settings_fields(settings_or_fields)
    return TactileReplica.options(**deployment_options(replicas, replica_cpus)).bind(fields, startup_timeout_s)


def build(args: dict[str, Any]):
    """The application builder ``serve deploy`` imports (docker/ray-serve.yaml: ``service.ray_serve:build``).
    ``args`` are settings fields (``store``, ``reload_poll_s``, ...); the config file's ``deployments`` section
    sets replicas and autoscaling."""
    from service.settings import Settings

    fields = dict(args or {})
    settings_fields(Settings(**fields))  # an invalid setting fails the deploy here, with pydantic's message
    return TactileReplica.bind(fields)


def replica_pids() -> dict[str, int]:
    """Replica id -> the pid of its actor process, for the live replicas of the application (from Ray's actor
    table: benches and tests kill replicas by pid, as a crash would)."""
    from ray._private import state

    out = {}
    prefix = f"SERVE_REPLICA::{APP_NAME}#{DEPLOYMENT}#"
    for info in state.actors(actor_state_name="ALIVE").values():
        name = info.get("Name") or ""
        if name.startswith(prefix):
            out[name[len(prefix) :]] = int(info["Pid"])
    return out


# ---- the proxy side -------------------------------------------------------------------------------------------


class ReplicaLossMiddleware:
    """In Ray's proxy: a stream socket whose replica went away (killed, crashed, drained) is closed with
    :data:`CLOSE_REPLICA_LOST` and a reason. Without it the proxy ends such a socket with no close frame at all, and
    the client cannot tell a lost replica from a network fault. HTTP answers the proxy wrote itself carry
    ``x-tactile-replica: proxy``."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] == "http":
            await self.app(scope, receive, self._named(send))
            return
        if scope["type"] != "websocket":
            await self.app(scope, receive, send)
            return
        state = {"accepted": False, "closed": False}

        async def tracking_receive():
            message = await receive()
            if message["type"] == "websocket.disconnect":
                state["closed"] = True
            return message

        async def tracking_send(message) -> None:
            if message["type"] == "websocket.accept":
                state["accepted"] = True
            elif message["type"] == "websocket.close":
                state["closed"] = True
            await send(message)

        try:
            await self.app(scope, tracking_receive, tracking_send)
        finally:
            if state["accepted"] and not state["closed"]:
                try:
                    await send(
                        {
                            "type": "websocket.close",
                            "code": CLOSE_REPLICA_LOST,
                            "reason": "the replica serving this stream stopped; reconnect",
                        }
                    )
                except Exception:  # the client is gone as well
                    pass

    @staticmethod
    def _named(send):
        """An answer no replica wrote (the proxy's own 500 for a request whose replica died, its 503s) says so:
        ``x-tactile-replica: proxy``."""

        async def named_send(message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", ()))
                if not any(k.lower() == b"x-tactile-replica" for k, _ in headers):
                    message = {**message, "headers": [*headers, (b"x-tactile-replica", b"proxy")]}
            await send(message)

        return named_send


def proxy_middlewares() -> list:
    """Ray's proxy callback (``RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH=service.ray_serve:proxy_middlewares``)."""
    from starlette.middleware import Middleware

    return [Middleware(ReplicaLossMiddleware)]


# ---- tactile-serve --ray --------------------------------------------------------------------------------------


def deploy(
    settings,
    replicas: int | str = 1,
    address: str | None = None,
    replica_cpus: float = 1.0,
    num_cpus: int | None = None,
    log_to_driver: bool = True,
) -> bool:
    """Connect to Ray at ``address`` (or start a local one), start Serve's proxy on the settings' host and port and
    deploy the app. ``num_cpus``: the CPUs of a local Ray (default: the machine's). Returns whether a local Ray was
    started here (the caller shuts it down)."""
    import ray

    local = address is None
    if ray.is_initialized():
        raise RuntimeError("Ray is already initialised in this process: deploy() connects or starts it itself")
    if local:
        # A local Ray's processes (the proxy's among them) inherit this environment: the proxy installs
        # ReplicaLossMiddleware. A cluster's nodes need it in theirs (docs/scale-out.md).
        os.environ.setdefault("RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH", PROXY_CALLBACK)
        # Ray starts its workers (the replicas and the proxy among them) at niceness 15, below everything else on
        # the machine: on a busy box they lost the cores to any other process (seen at 19 under a niced driver).
        # A replica serves streams; it runs at the priority a plain tactile-serve would.
        os.environ.setdefault("RAY_worker_niceness", "0")
        # address="local": a new instance even where `ray start` left a cluster (ray.init() alone would join it).
        ray.init(
            address="local",
            num_cpus=num_cpus,
            include_dashboard=False,
            configure_logging=False,
            log_to_driver=log_to_driver,
        )
    else:
        ray.init(address=address, configure_logging=False, log_to_driver=log_to_driver)
    serve.start(http_options={"host": settings.host, "port": settings.port})
    serve.run(application(settings, replicas, replica_cpus), name=APP_NAME, route_prefix="/", blocking=False)
    return local


def main(settings, replicas: int | str = 1, address: str | None = None, replica_cpus: float = 1.0) -> None:
    """Deploy, then hold until SIGINT/SIGTERM; then delete the application (and stop a Ray started here)."""
    import ray

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    local = deploy(settings, replicas, address, replica_cpus)
    print(
        f"tactile-serve: Ray Serve application {APP_NAME!r} ({replicas} replicas) on http://{settings.host}:"
        f"{settings.port} (Ray at {address or 'a local instance'})",
        flush=True,
    )
    try:
        stop.wait()
    finally:
        try:
            serve.delete(APP_NAME)
        finally:
            if local:
                serve.shutdown()
                ray.shutdown()
