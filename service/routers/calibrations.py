"""The calibrations API: adapt a sensor's model to its fingertip from a few labelled frames, and roll back.

``POST /v1/sensors/{id}/calibrations`` validates the whole upload before anything is written (every problem is a
JSON 4xx naming the row or file), stores it as a queued job and answers 202; a worker process does the fitting
(``service.calibration``). The job's schema lives here, apart from the inference schemas.
"""

from __future__ import annotations

import asyncio
from typing import Any, Literal

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.datastructures import UploadFile

from model_store import SensorRecord, StoreError
from service.bodies import expect_fields, read_form
from service.calibration import JobConflict, QueueFull
from service.deps import ApiKeyDep, SettingsDep, StoreDep, TableDep
from service.errors import ApiError, store_error, unavailable
from service.routers.models import scrubbed
from service.schemas import AUTH_ERRORS, ERRORS

router = APIRouter(tags=["calibrations"])


class CalibrationJob(BaseModel):
    id: str
    sensor: str
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    frames: int
    progress: float
    eta_s: float | None = None
    stage: str | None = None
    # {"before": {target: MAE}, "after": {...}, "score_before", "score_after", "fit_frames", "heldout_frames", ...}
    metrics: dict[str, Any] | None = None
    model: str | None = None  # name:version of the adapter, on success
    parent: str | None = None
    error: str | None = None
    created: str | None = None
    started: str | None = None
    finished: str | None = None


def _job(rec: dict) -> CalibrationJob:
    return CalibrationJob.model_validate({k: rec.get(k) for k in CalibrationJob.model_fields if k in rec})


def _manager(request: Request):
    return request.app.state.calibrations


async def _store_call(fn, *args):
    try:
        return await asyncio.to_thread(fn, *args)
    except StoreError as e:
        # The store is the bound method's, or (calibration_parent(store, ...)) the first argument.
        raise scrubbed(store_error(e), getattr(fn, "__self__", None) or (args[0] if args else None)) from None


_MULTIPART = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["targets", "frames"],
                    "properties": {
                        "targets": {
                            "type": "string",
                            "format": "binary",
                            "description": "CSV: sensor_image + pose_z/pose_Rx/...",
                        },
                        "frames": {
                            "type": "array",
                            "items": {"type": "string", "format": "binary"},
                            "description": "one file per CSV row, named as its sensor_image",
                        },
                        "seed": {"type": "integer"},
                    },
                }
            }
        },
    }
}


@router.post(
    "/v1/sensors/{sensor_id}/calibrations",
    status_code=202,
    response_model=CalibrationJob,
    responses={**ERRORS, **AUTH_ERRORS, 409: {"model": dict}},
    openapi_extra=_MULTIPART,
)
async def start_calibration(sensor_id: str, request: Request, _: ApiKeyDep, store: StoreDep, settings: SettingsDep):
    """Queue a calibration of a registered sensor from a CSV of labels and one frame per row."""
    from tactile.calibration import CalibrationError, calibration_parent, prepare_set
    from tactile.checkpoint import CheckpointError, read_manifest

    manager = _manager(request)
    record = await _store_call(store.get_sensor, sensor_id)
    # Checked before the body is read (cheap refusals), and again when the job is queued.
    active = await asyncio.to_thread(manager.active_for, sensor_id)
    if active:
        raise _conflict(sensor_id, active)
    if manager.queue_full():
        raise _queue_full(settings)
    form = await read_form(request, max_files=settings.calibration_max_frames + 1, max_fields=8)
    try:
        expect_fields(
            form,
            {
                "targets": "the CSV of labels (a file)",
                "frames": "one PNG/JPEG file per CSV row, named as its sensor_image",
                "seed": "an integer (text)",
            },
        )
        targets = form.getlist("targets")
        if len(targets) != 1:
            raise ApiError(422, "multipart field 'targets' (the CSV) is required once", code="validation_error")
        csv_bytes = await targets[0].read() if isinstance(targets[0], UploadFile) else targets[0].encode()
        seed_text = form.get("seed")
        try:
            seed = int(seed_text) if isinstance(seed_text, str) and seed_text.strip() else 0
        except ValueError:
            raise ApiError(422, f"seed {seed_text!r} is not an integer", code="validation_error") from None
        frames: dict[str, bytes] = {}
        for i, part in enumerate(form.getlist("frames")):
            if not isinstance(part, UploadFile) or not part.filename:
                raise ApiError(
                    422, f"frames[{i}] must be a file whose name is its CSV sensor_image", code="validation_error"
                )
            name = part.filename.replace("\\", "/").rsplit("/", 1)[-1]
            if name in frames:
                raise ApiError(422, f"frame {name!r} was uploaded twice", code="validation_error")
            if part.size is not None and part.size > settings.max_frame_bytes:
                raise ApiError(
                    413,
                    f"frame {name!r} is {part.size} bytes; the limit is {settings.max_frame_bytes}",
                    code="too_large",
                )
            frames[name] = await part.read(settings.max_frame_bytes + 1)
    finally:
        await form.close()
    if not frames:
        raise ApiError(
            422, "no frames uploaded (multipart field 'frames', one file per CSV row)", code="validation_error"
        )
    pname, pversion = await _store_call(calibration_parent, store, record.model)
    pinfo = await _store_call(store.resolve, f"{pname}:{pversion}")
    try:
        meta = read_manifest(pinfo.manifest)
    except CheckpointError as e:
        raise ApiError(409, f"the sensor's model {pinfo.ref} cannot be calibrated: {e}", code="conflict") from None

    def validate():
        prepare_set(
            csv_bytes,
            frames,
            meta,
            record.preprocess_overrides or None,
            min_frames=settings.calibration_min_frames,
            max_frames=settings.calibration_max_frames,
            max_side=settings.max_frame_side,
            max_bytes=settings.max_frame_bytes,
        )

    try:
        await asyncio.to_thread(validate)
    except CalibrationError as e:
        raise ApiError(422, str(e), code="bad_calibration_data") from None
    from model_store.calibrations import check_frame_name

    try:
        for name in frames:
            check_frame_name(name)
    except StoreError as e:
        raise ApiError(422, str(e), code="bad_calibration_data") from None
    try:
        rec = await asyncio.to_thread(
            manager.submit,
            sensor_id,
            lambda: manager.jobs.create(sensor_id, csv_bytes, frames, parent=pinfo.ref, seed=seed),
        )
    except JobConflict as e:
        raise _conflict(sensor_id, str(e)) from None
    except QueueFull:
        raise _queue_full(settings) from None
    return JSONResponse(_job(rec).model_dump(), status_code=202, headers={"Location": f"/v1/calibrations/{rec['id']}"})


def _conflict(sensor_id: str, active: str) -> ApiError:
    return ApiError(
        409,
        f"sensor {sensor_id!r} already has calibration {active} queued or running; wait for it or "
        f"DELETE /v1/calibrations/{active}",
        code="conflict",
    )


def _queue_full(settings) -> ApiError:
    # A calibration takes minutes: asking again within a second would only be refused again.
    return unavailable(
        f"{settings.calibration_queue_size} calibrations are already waiting; try again later",
        max(30, settings.retry_after_s),
        code="queue_full",
    )


async def _get(manager, job_id: str) -> dict:
    try:
        return await asyncio.to_thread(manager.jobs.get, job_id)
    except StoreError as e:
        raise scrubbed(store_error(e), getattr(manager, "store", None)) from None


@router.get("/v1/calibrations/{job_id}", response_model=CalibrationJob, responses=ERRORS)
async def get_calibration(job_id: str, request: Request):
    return _job(await _get(_manager(request), job_id))


@router.get("/v1/sensors/{sensor_id}/calibrations", response_model=list[CalibrationJob], responses=ERRORS)
async def list_calibrations(sensor_id: str, request: Request, store: StoreDep):
    await _store_call(store.get_sensor, sensor_id)
    return [_job(r) for r in await asyncio.to_thread(_manager(request).jobs.list, sensor_id)]


@router.delete("/v1/calibrations/{job_id}", response_model=CalibrationJob, responses={**ERRORS, **AUTH_ERRORS})
async def cancel_calibration(job_id: str, request: Request, _: ApiKeyDep):
    """Cancel a queued or running calibration; one that already ended is 409."""
    manager = _manager(request)
    rec = await _get(manager, job_id)
    if rec["status"] in ("succeeded", "failed", "cancelled"):
        raise ApiError(409, f"calibration {job_id} already ended ({rec['status']})", code="conflict")
    rec = await asyncio.to_thread(manager.cancel, job_id)
    return _job(rec)


@router.post("/v1/sensors/{sensor_id}/rollback", responses={**ERRORS, **AUTH_ERRORS})
async def rollback_sensor(sensor_id: str, _: ApiKeyDep, store: StoreDep, table: TableDep):
    """Bind the sensor back to the model it had before its last re-binding (the two swap, so a second rollback
    undoes the first)."""
    record = await _store_call(store.get_sensor, sensor_id)
    if not record.previous_model:
        raise ApiError(409, f"sensor {sensor_id!r} has no earlier binding to roll back to", code="conflict")
    fields = record.model_dump()
    if record.previous_preprocess_overrides is not None:
        # The calibration also turned the skin or set its gamma: its preprocessing goes back with the binding.
        from tactile.calibration import with_preprocess_overrides

        fields = with_preprocess_overrides(record, record.previous_preprocess_overrides)
    new = SensorRecord(**{**fields, "model": record.previous_model, "previous_model": record.model})
    await _store_call(store.put_sensor, new)
    table.poke()
    return {"id": sensor_id, "model": new.model, "previous_model": new.previous_model}
