"""Batch prediction for a sensor: ``POST /v1/predict`` (multipart files or JSON base64)."""

from __future__ import annotations

from fastapi import APIRouter, Request

from service.bodies import content_kind, expect_fields, form_files, form_text, json_body_doc, read_form, read_json
from service.codec import check_frame_count, check_frame_pixels, decode_base64_frames
from service.deps import SettingsDep, TableDep
from service.domain import Priority
from service.schemas import ERRORS, PredictRequest, PredictResponse

router = APIRouter(tags=["inference"])

_MULTIPART = {
    "type": "object",
    "required": ["sensor", "frames"],
    "properties": {
        "sensor": {"type": "string"},
        "frames": {"type": "array", "items": {"type": "string", "format": "binary"}, "description": "PNG/JPEG frames"},
    },
}


@router.post(
    "/v1/predict",
    response_model=PredictResponse,
    responses=ERRORS,
    openapi_extra=json_body_doc(PredictRequest, multipart=_MULTIPART),
)
async def predict(request: Request, table: TableDep, settings: SettingsDep) -> PredictResponse:
    """Contact targets (z mm, Rx/Ry deg, Fx/Fy/Fz N) for each frame, in input order, with the sensor's preprocessing."""
    if content_kind(request) == "json":
        body = await read_json(request, PredictRequest)
        sensor = body.sensor
        check_frame_count(len(body.frames), settings)
        frames = decode_base64_frames(body.frames, settings)
    else:
        form = await read_form(request, max_files=settings.max_frames_per_request, max_fields=8)
        try:
            expect_fields(form, {"sensor": "the sensor id (text)", "frames": "PNG/JPEG files, one part per frame"})
            sensor = form_text(form, "sensor", required=True)
            check_frame_count(len(form.getlist("frames")), settings)
            frames = await form_files(form, "frames", settings.max_frame_bytes)
            check_frame_pixels(frames, settings)
        finally:
            await form.close()
    route = await table.route_for_sensor(sensor)
    result = await route.infer(frames, Priority.BATCH)
    candidate = table.canary_for(sensor)
    if candidate is not None:  # a share of requests also runs on the sensor's candidate, after this answer
        request.app.state.canary.maybe_compare(sensor, frames, result, candidate)
    return PredictResponse(
        sensor=sensor,
        model=result.model,
        version=result.version,
        units=result.units,
        predictions=result.predictions,
        trust=result.trust,
        latency_ms=round(result.latency_ms, 3),
    )
