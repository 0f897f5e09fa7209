"""Open Inference Protocol (KServe v2) inference over JSON: frames as BYTES, base64-encoded."""

from __future__ import annotations

import asyncio
import math

from fastapi import APIRouter, Request

import tactile
from model_store import StoreError
from service.codec import check_frame_count, decode_base64_frames
from service.deps import SettingsDep, StoreDep, TableDep
from service.domain import Priority
from service.errors import bad_request, store_error
from service.schemas import (
    ERRORS,
    InferOutputTensor,
    InferRequest,
    InferResponse,
    ModelMetadataResponse,
    ServerMetadataResponse,
    TensorMetadata,
)
from service.serving_table import Route, ServingTable

router = APIRouter(tags=["open inference protocol"])


@router.get("/v2", response_model=ServerMetadataResponse)
async def server_metadata() -> ServerMetadataResponse:
    return ServerMetadataResponse(name="tactile-serve", version=tactile.__version__, extensions=["sensor_parameter"])


async def _route(table: ServingTable, name: str, version: str | None, parameters: dict | None) -> Route:
    sensor = (parameters or {}).get("sensor")
    if sensor is None:
        return await table.route_for_model(name, version)
    if not isinstance(sensor, str):
        raise bad_request("parameters.sensor must be a sensor id string")
    sroute = await table.route_for_sensor(sensor)
    if version is None and sroute.version.name == name:
        return sroute  # exactly what /v1/predict and the stream serve for this sensor
    mroute = await table.route_for_model(name, version)
    return Route(mroute.version, sroute.sensor)


def _frames_of(body: InferRequest, settings) -> list[bytes]:
    if len(body.inputs) != 1:
        raise bad_request(f"expected exactly one input tensor of frames, got {len(body.inputs)}")
    tensor = body.inputs[0]
    if tensor.datatype != "BYTES":
        raise bad_request(
            f"input {tensor.name!r} has datatype {tensor.datatype!r}; frames are sent as BYTES (base64 PNG/JPEG)"
        )
    if not tensor.shape or any(d < 0 for d in tensor.shape):
        raise bad_request(f"input {tensor.name!r} has shape {tensor.shape}; expected [N] or [N, 1]")
    data = tensor.data
    if data and all(isinstance(d, list) for d in data):  # [[b64], [b64]] for shape [N, 1]
        data = [x for row in data for x in row]
    n = math.prod(tensor.shape)
    if n != len(data):
        raise bad_request(f"input {tensor.name!r}: shape {tensor.shape} holds {n} elements but data has {len(data)}")
    check_frame_count(len(data), settings)
    return decode_base64_frames(data, settings, where="inputs[0].data")


async def _infer(name: str, version: str | None, body: InferRequest, request: Request, table, settings):
    frames = _frames_of(body, settings)
    route = await _route(table, name, version, body.parameters)
    known = [*route.version.predictor.target_names, *TRUST_OUTPUTS]
    wanted = [o.name for o in body.outputs] if body.outputs else known
    unknown = [w for w in wanted if w not in known]
    if unknown:
        raise bad_request(f"unknown outputs {unknown}; this model has {known}")
    result = await route.infer(frames, Priority.BATCH)
    n = len(frames)
    outputs = [
        InferOutputTensor(
            name=t,
            shape=[n],
            parameters={"unit": result.units[t]},
            data=result.values[:, result.target_names.index(t)].tolist(),
        )
        for t in wanted
        if t in result.target_names
    ]
    params: dict = {"sensor": route.sensor.id} if route.sensor else {}
    trust_tensors, trust_params = _trust_outputs(result.trust, n)
    outputs += [trust_tensors[t] for t in wanted if t in trust_tensors]
    params.update(trust_params)
    return InferResponse(
        model_name=result.model, model_version=result.version, id=body.id, parameters=params or None, outputs=outputs
    )


# Per-frame trust (tactile.trust) as extra output tensors; a tensor that cannot be computed is left out and the
# response's parameters say why (ood_unavailable, contact_unavailable), so old checkpoints still answer.
TRUST_OUTPUTS = ("ood_score", "ood_level", "out_of_range", "contact")


def _trust_outputs(trust: list[dict], n: int) -> tuple[dict[str, InferOutputTensor], dict]:
    tensors: dict[str, InferOutputTensor] = {}
    params: dict = {}
    first = trust[0] if trust else {}
    if first.get("ood_score") is not None:
        tensors["ood_score"] = InferOutputTensor(name="ood_score", shape=[n], data=[t["ood_score"] for t in trust])
        tensors["ood_level"] = InferOutputTensor(
            name="ood_level", shape=[n], datatype="BYTES", data=[t["ood_level"] for t in trust]
        )
    else:
        params["ood_unavailable"] = first.get("ood_reason") or "no frames"
    tensors["out_of_range"] = InferOutputTensor(
        name="out_of_range",
        shape=[n],
        datatype="BYTES",
        parameters={"format": "comma-separated target names; empty: none"},
        data=[",".join(t["out_of_range"]) for t in trust],
    )
    if first.get("contact") is not None:
        tensors["contact"] = InferOutputTensor(
            name="contact",
            shape=[n],
            datatype="BOOL",
            parameters={"basis": first["contact_basis"]},
            data=[t["contact"] for t in trust],
        )
        if first.get("contact_reason"):
            params["contact_note"] = first["contact_reason"]
    else:
        params["contact_unavailable"] = first.get("contact_reason") or "no frames"
    return tensors, params


@router.post("/v2/models/{name}/infer", response_model=InferResponse, responses=ERRORS)
async def infer(name: str, body: InferRequest, request: Request, table: TableDep, settings: SettingsDep):
    """Contact targets for a batch of frames, one FP32 output per target (in units: mm, deg, N)."""
    return await _infer(name, None, body, request, table, settings)


@router.post("/v2/models/{name}/versions/{version}/infer", response_model=InferResponse, responses=ERRORS)
async def infer_version(
    name: str, version: str, body: InferRequest, request: Request, table: TableDep, settings: SettingsDep
):
    return await _infer(name, version, body, request, table, settings)


@router.get("/v2/models/{name}", response_model=ModelMetadataResponse, responses=ERRORS)
async def model_metadata(name: str, table: TableDep, store: StoreDep) -> ModelMetadataResponse:
    route = await table.route_for_model(name)
    predictor = route.version.predictor
    try:
        versions = [v.version for v in await asyncio.to_thread(store.versions, name)]
    except StoreError as e:
        raise store_error(e) from None
    return ModelMetadataResponse(
        name=name,
        versions=versions,
        platform="pytorch_safetensors",
        inputs=[
            TensorMetadata(name="frames", datatype="BYTES", shape=[-1], parameters={"encoding": "base64 PNG/JPEG"})
        ],
        outputs=[
            *(
                TensorMetadata(name=t, datatype="FP32", shape=[-1], parameters={"unit": predictor.units[t]})
                for t in predictor.target_names
            ),
            TensorMetadata(name="ood_score", datatype="FP32", shape=[-1], parameters={"optional": True}),
            TensorMetadata(name="ood_level", datatype="BYTES", shape=[-1], parameters={"optional": True}),
            TensorMetadata(name="out_of_range", datatype="BYTES", shape=[-1]),
            TensorMetadata(name="contact", datatype="BOOL", shape=[-1], parameters={"optional": True}),
        ],
    )
