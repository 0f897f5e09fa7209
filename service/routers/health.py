"""Liveness and readiness (Open Inference Protocol paths, as KServe and Triton clients expect)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service.deps import TableDep
from service.schemas import ErrorResponse, LiveResponse, ModelReadyResponse, ReadyResponse, ReadyVersion
from service.serving_table import label

router = APIRouter(tags=["health"])


@router.get("/v2/health/live", response_model=LiveResponse)
async def live() -> LiveResponse:
    """The process answers (models may still be loading)."""
    return LiveResponse()


def readiness(table) -> ReadyResponse:
    """This process's readiness: what ``/v2/health/ready`` answers, and what a Ray Serve replica's health check
    goes by (service/ray_serve.py)."""
    snap = table.snapshot
    users: dict = {}
    for s in snap.sensors.values():
        if s.serving is not None:
            users[s.serving] = users.get(s.serving, 0) + 1
    served = []
    for key in sorted(snap.models):
        refs = sorted(r for r, k in snap.refs.items() if k == key)
        served.append(ReadyVersion(model=key[0], version=key[1], refs=refs, sensors=users.get(key, 0)))
    return ReadyResponse(
        ready=table.ready,
        models=served,
        loading=sorted(label(k) for k in table.loading()),
        # Versions that failed to load, and models whose default reference points at nothing (an alias at a
        # removed version): both are wanted and not served.
        failed=sorted(label(k) for k in snap.failures)
        + sorted(f"{n} (unresolvable: {why})" for n, why in snap.unresolved.items()),
        seconds_to_ready=table.ready_after_s,
        error=table.initial_error,
    )


@router.get("/v2/health/ready", response_model=ReadyResponse, responses={503: {"model": ReadyResponse}})
async def ready(table: TableDep):
    """200 once every served model is loaded and warmed, 503 before."""
    body = readiness(table)
    return JSONResponse(body.model_dump(), status_code=200 if body.ready else 503)


@router.get(
    "/v2/models/{name}/ready",
    response_model=ModelReadyResponse,
    responses={400: {"model": ErrorResponse}, 404: {"model": ErrorResponse}, 503: {"model": ModelReadyResponse}},
)
async def model_ready(name: str, table: TableDep):
    """200 when the model's default version (production, else latest) is loaded and warmed."""
    snap = table.snapshot
    key = snap.refs.get(name)
    if key is None:
        # Unknown names get a 404 (and malformed ones a 400) from the same lookup the inference path uses.
        state = table.model_state(name)
        if state["status"] == "not_served" and name not in snap.wanted_refs:
            await table.route_for_model(name)  # raises 404/400 for unknown or invalid names
        # Whatever else of the model is loaded, its default reference is not: never "ready" beside a 503.
        status = state["status"] if state["status"] != "ready" else "loading"
        body = ModelReadyResponse(name=name, ready=False, status=status)
        return JSONResponse(body.model_dump(), status_code=503)
    return ModelReadyResponse(name=name, ready=True, version=key[1], status="ready")
