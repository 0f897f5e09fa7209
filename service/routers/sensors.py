"""The sensors API: the fingertips the service knows, each bound to a model reference."""

from __future__ import annotations

import asyncio
import base64
import json

from fastapi import APIRouter, Query, Request, Response
from pydantic import ValidationError

from model_store import SensorRecord, StoreError
from model_store.errors import ConflictError, NotFoundError
from service.bodies import (
    content_kind,
    expect_fields,
    form_files,
    form_text,
    json_body_doc,
    read_form,
    read_json,
    validation_error,
)
from service.codec import check_frame_pixels, decode_base64_frames
from service.deps import ApiKeyDep, DecoderDep, SettingsDep, StoreDep, TableDep
from service.domain import BadFrame
from service.errors import ApiError, store_error
from service.routers.models import scrubbed
from service.schemas import (
    AUTH_ERRORS,
    ERRORS,
    SensorCreate,
    SensorCreated,
    SensorInfo,
    ShiftScore,
    scrub_paths,
)
from service.serving_table import SensorState, ServingTable
from tactile.checkpoint import CheckpointError
from tactile.frames import encode_png
from tactile.preprocess import OverrideError, validate_overrides

router = APIRouter(tags=["sensors"])


def _info(record: SensorRecord, state: SensorState | None, store=None) -> SensorInfo:
    if state is None or state.ref != record.model:
        # In the store but not yet seen by the serving table (registered a moment ago): the next reload loads it.
        status, version, wanted, error = "loading", None, None, None
    else:
        status = state.status
        version = state.serving[1] if state.serving else None
        wanted = state.wanted[1] if state.wanted else None
        error = state.error
    return SensorInfo(
        id=record.id,
        model=record.model,
        version=version,
        wanted_version=wanted,
        status=status,
        error=scrub_paths(error, store.root) if store is not None else error,
        preprocess_overrides=record.preprocess_overrides,
        notes=record.notes,
        created=record.created,
        has_reference_frame=bool(record.reference_frame),
    )


async def _store_call(fn, *args, **kwargs):
    try:
        return await asyncio.to_thread(fn, *args, **kwargs)
    except StoreError as e:
        raise scrubbed(store_error(e), getattr(fn, "__self__", None)) from None


# GET /v1/sensors pages. At 10,000 sensors the whole list was 1.85 MB in 1.5 s, read from every record file
# (83b99ae); from the loaded table a page of 100 is 24 KB and of 1000 (the maximum) 240 KB, each in ~7 ms through
# the in-process test client (2026-12-15, the 2-core box).
LIST_DEFAULT_LIMIT = 100
LIST_MAX_LIMIT = 1000


@router.get("/v1/sensors", response_model=list[SensorInfo])
async def list_sensors(
    request: Request,
    response: Response,
    store: StoreDep,
    table: TableDep,
    limit: int = Query(LIST_DEFAULT_LIMIT, ge=1, le=LIST_MAX_LIMIT, description="sensors per page"),
    offset: int = Query(0, ge=0, description="sensors to skip (by id order)"),
):
    """The sensors the service serves, by id, a page at a time (from the service's loaded table, in memory). The
    body is the page, a list; ``X-Total-Count`` is the number of sensors, and while more follow ``Link`` names the
    next page (``rel="next"``) and ``X-Next-Offset`` its offset. A sensor registered a moment ago appears after the
    next reload (immediate after a registration through the API); ``GET /v1/sensors/{id}`` reads the store."""
    states = table.snapshot.sensors
    ids = sorted(states)
    page = ids[offset : offset + limit]
    response.headers["X-Total-Count"] = str(len(ids))
    if offset + limit < len(ids):
        nxt = offset + limit
        response.headers["X-Next-Offset"] = str(nxt)
        response.headers["Link"] = f'<{request.url.path}?limit={limit}&offset={nxt}>; rel="next"'
    return [_info(states[i].record, states[i], store) for i in page]


@router.get("/v1/sensors/{sensor_id}", response_model=SensorInfo, responses=ERRORS)
async def get_sensor(sensor_id: str, store: StoreDep, table: TableDep):
    record = await _store_call(store.get_sensor, sensor_id)
    return _info(record, table.snapshot.sensors.get(sensor_id), store)


_SENSOR_MULTIPART = {
    "type": "object",
    "required": ["id", "model"],
    "properties": {
        "id": {"type": "string"},
        "model": {"type": "string"},
        "preprocess_overrides": {"type": "string", "description": "JSON object"},
        "notes": {"type": "string"},
        "replace": {"type": "boolean"},
        "sample_frames": {
            "type": "array",
            "items": {"type": "string", "format": "binary"},
            "description": "PNG/JPEG frames for a distribution-shift score ('frames' is taken too)",
        },
        "reference_frame": {"type": "string", "format": "binary", "description": "the fingertip touching nothing"},
    },
}


async def _parse_create(request: Request, settings) -> tuple[SensorCreate, list[bytes], bytes | None]:
    kind = content_kind(request)
    if kind == "json":
        body = await read_json(request, SensorCreate)
        samples = body.sample_frames or []
        if len(samples) > settings.max_sample_frames:
            raise ApiError(
                413, f"{len(samples)} sample frames; the limit is {settings.max_sample_frames}", code="too_large"
            )
        reference = None
        if body.reference_frame is not None:
            reference = decode_base64_frames([body.reference_frame], settings, where="reference_frame")[0]
        return body, decode_base64_frames(samples, settings, where="sample_frames"), reference
    form = await read_form(request, max_files=settings.max_sample_frames + 1, max_fields=16)
    try:
        expect_fields(form, _SENSOR_FIELDS)
        overrides_text = form_text(form, "preprocess_overrides")
        try:
            overrides = json.loads(overrides_text) if overrides_text else {}
        except ValueError as e:
            raise ApiError(400, f"preprocess_overrides is not valid JSON: {e}", code="bad_json") from None
        fields = {
            "id": form_text(form, "id", required=True),
            "model": form_text(form, "model", required=True),
            "replace": (form_text(form, "replace") or "false").lower() in ("1", "true", "yes"),
        }
        # Only what the form gives counts as given (a replace keeps the rest from the existing record).
        if overrides_text is not None:
            fields["preprocess_overrides"] = overrides
        notes = form_text(form, "notes")
        if notes is not None:
            fields["notes"] = notes
        try:
            body = SensorCreate.model_validate(fields)
        except ValidationError as e:
            raise validation_error(e) from None
        frames = await form_files(form, "sample_frames", settings.max_frame_bytes)
        frames += await form_files(form, "frames", settings.max_frame_bytes)
        references = await form_files(form, "reference_frame", settings.max_frame_bytes)
        if len(references) > 1:
            raise ApiError(422, f"{len(references)} reference_frame parts; send one", code="validation_error")
        if len(frames) > settings.max_sample_frames:
            raise ApiError(
                413, f"{len(frames)} sample frames; the limit is {settings.max_sample_frames}", code="too_large"
            )
    finally:
        await form.close()
    return body, frames, (references[0] if references else None)


@router.post(
    "/v1/sensors",
    status_code=201,
    response_model=SensorCreated,
    responses={**ERRORS, **AUTH_ERRORS, 409: {"model": dict}},
    openapi_extra=json_body_doc(SensorCreate, multipart=_SENSOR_MULTIPART),
)
async def register_sensor(
    request: Request, _: ApiKeyDep, store: StoreDep, table: TableDep, decoder: DecoderDep, settings: SettingsDep
):
    """Register a fingertip bound to a model reference. With sample frames, the answer carries a
    distribution-shift score of those frames against the model's training data."""
    body, frames, reference = await _parse_create(request, settings)
    check_frame_pixels(frames + ([reference] if reference is not None else []), settings)
    existing = None
    try:
        existing = await asyncio.to_thread(store.get_sensor, body.id)
    except NotFoundError:
        pass
    except StoreError as e:
        raise scrubbed(store_error(e), store) from None
    if existing is not None and not body.replace:
        raise _exists(body.id)
    # A replace re-binds the sensor and takes what the request gives; what it does not give (notes,
    # preprocess_overrides, the reference frame) is kept, and the old binding becomes previous_model (a rollback
    # undoes the replace). The answer's "kept" lists what was kept.
    given = body.model_fields_set
    overrides = body.preprocess_overrides
    notes = body.notes
    kept: list[str] = []
    previous_model = None
    if existing is not None:
        if "preprocess_overrides" not in given and existing.preprocess_overrides:
            overrides = existing.preprocess_overrides
            kept.append("preprocess_overrides")
        if "notes" not in given and existing.notes:
            notes = existing.notes
            kept.append("notes")
        if reference is None and existing.reference_frame:
            kept.append("reference_frame")
        previous_model = existing.model if existing.model != body.model else existing.previous_model
        if previous_model:
            kept.append("previous_model")
    info = await _store_call(store.resolve, body.model)
    _check_overrides(info.checkpoint.get("preprocess") or {}, overrides)
    shift = None
    shift_error = None
    reference_text = None
    predictor = await _predictor(table, info.name, info.version) if (reference is not None or frames) else None
    if reference is not None:
        # Stored processed, exactly as the model's input is made for this sensor: the contact flag compares the two.
        try:
            processed = await decoder.prepare(predictor, overrides or None, [reference])
        except BadFrame as e:
            raise BadFrame(f"reference_frame: {e.message}", code=e.code) from None
        reference_text = base64.b64encode(encode_png(processed[0])).decode("ascii")
    if frames:
        processed = await decoder.prepare(predictor, overrides or None, frames)
        try:
            result = await asyncio.to_thread(predictor.shift_score, processed)
        except CheckpointError as e:  # e.g. a checkpoint trained before shift references existed
            shift_error = f"no distribution-shift score: {e}"
        else:
            shift = ShiftScore(
                score=float(result["score"]),
                level=str(result["level"]),
                details=result.get("details") or {},
                frames=len(frames),
            )
    if reference_text is None and existing is not None:
        reference_text = existing.reference_frame
    record = SensorRecord(
        id=body.id,
        model=body.model,
        preprocess_overrides=overrides,
        notes=notes,
        reference_frame=reference_text,
        previous_model=previous_model,
        **({"created": existing.created} if existing is not None else {}),
    )
    try:
        # replace=False: created only if no sensor has this id, checked under the store's lock (two registrations
        # of one id cannot both succeed).
        record = await asyncio.to_thread(store.put_sensor, record, replace=existing is not None)
    except ConflictError:
        raise _exists(body.id) from None
    except StoreError as e:
        raise scrubbed(store_error(e), store) from None
    table.poke()
    out = _info(record, None).model_dump()
    out["wanted_version"] = info.version
    return SensorCreated(
        **out,
        shift=shift,
        shift_error=shift_error,
        replaced=existing is not None,
        kept=kept if existing is not None else None,
    )


def _exists(sensor_id: str) -> ApiError:
    return ApiError(409, f'sensor {sensor_id!r} exists; DELETE it first or send "replace": true', code="conflict")


_SENSOR_FIELDS = {
    "id": "the sensor id (text)",
    "model": "name, name:alias or name:version (text)",
    "preprocess_overrides": "a JSON object (text)",
    "notes": "text",
    "replace": "true/false",
    "sample_frames": "PNG/JPEG files for a distribution-shift score ('frames' is taken too)",
    "frames": "same as sample_frames",
    "reference_frame": "one PNG/JPEG file of the fingertip touching nothing",
}


def _check_overrides(checkpoint_preprocess: dict, overrides: dict) -> None:
    if not overrides:
        return
    try:
        validate_overrides(overrides, checkpoint_preprocess)
    except OverrideError as e:
        raise ApiError(422, str(e), code="validation_error") from None


async def _predictor(table: ServingTable, name: str, version: str):
    try:
        return await table.predictor_for(name, version)
    except StoreError as e:
        raise scrubbed(store_error(e), table.store) from None


@router.delete("/v1/sensors/{sensor_id}", status_code=204, responses={**ERRORS, **AUTH_ERRORS})
async def delete_sensor(sensor_id: str, _: ApiKeyDep, store: StoreDep, table: TableDep):
    await _store_call(store.delete_sensor, sensor_id)
    table.poke()
    return Response(status_code=204)
