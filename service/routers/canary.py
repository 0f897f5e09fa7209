"""Canary comparisons of a sensor: ``PUT/GET/DELETE /v1/sensors/{id}/canary`` (HTTP frames only)."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Request
from pydantic import BaseModel, ConfigDict, Field

from model_store import SensorRecord
from service.deps import ApiKeyDep, StoreDep, TableDep
from service.errors import ApiError
from service.schemas import AUTH_ERRORS, ERRORS

router = APIRouter(tags=["sensors"])


class CanarySet(BaseModel):
    model_config = ConfigDict(extra="forbid")

    model: str = Field(description="The candidate model reference (e.g. default:staging, cal-lab_tip_7:2)")
    share: float = Field(gt=0.0, le=1.0, description="Fraction of the sensor's HTTP requests also run on it")


class CanaryState(BaseModel):
    sensor: str
    model: str | None = Field(None, description="The candidate reference set on the sensor")
    share: float = 0.0
    loaded: bool = Field(False, description="The candidate is loaded and being compared")
    candidate: str | None = Field(None, description="name:version the comparisons below were made with")
    frames_compared: int = 0
    errors: int = 0
    mean_abs_diff: dict[str, float] = Field(default_factory=dict, description="Per target, candidate vs served")
    recent: list[dict] = Field(default_factory=list, description="The last comparisons: both answers per frame")


def _state(request: Request, table, record: SensorRecord) -> CanaryState:
    return CanaryState(
        sensor=record.id,
        model=record.canary,
        share=record.canary_share if record.canary else 0.0,
        loaded=table.canary_for(record.id) is not None,
        **request.app.state.canary.summary(record.id),
    )


@router.get("/v1/sensors/{sensor_id}/canary", response_model=CanaryState, responses=ERRORS)
async def get_canary(sensor_id: str, request: Request, store: StoreDep, table: TableDep) -> CanaryState:
    """The sensor's canary and what it has recorded: both answers for each compared frame, and the mean difference."""
    record = await asyncio.to_thread(store.get_sensor, sensor_id)
    return _state(request, table, record)


@router.put("/v1/sensors/{sensor_id}/canary", response_model=CanaryState, responses={**ERRORS, **AUTH_ERRORS})
async def set_canary(
    sensor_id: str, body: CanarySet, request: Request, _: ApiKeyDep, store: StoreDep, table: TableDep
) -> CanaryState:
    """Run ``share`` of the sensor's HTTP requests on ``model`` too (after answering them from the bound model)."""
    record = await asyncio.to_thread(store.get_sensor, sensor_id)
    if body.model == record.model:
        raise ApiError(422, f"the canary {body.model!r} is the model the sensor is bound to", code="validation_error")
    record = record.model_copy(update={"canary": body.model, "canary_share": body.share})
    record = await asyncio.to_thread(store.put_sensor, record)
    request.app.state.canary.forget(sensor_id)
    table.poke()
    return _state(request, table, record)


@router.delete("/v1/sensors/{sensor_id}/canary", response_model=CanaryState, responses={**ERRORS, **AUTH_ERRORS})
async def delete_canary(
    sensor_id: str, request: Request, _: ApiKeyDep, store: StoreDep, table: TableDep
) -> CanaryState:
    """Stop the canary (what it recorded stays readable until the next one starts)."""
    record = await asyncio.to_thread(store.get_sensor, sensor_id)
    record = await asyncio.to_thread(store.put_sensor, record.model_copy(update={"canary": None, "canary_share": 0.0}))
    table.poke()
    return _state(request, table, record)
