"""Request and response schemas, one family per concern (they are also the OpenAPI document)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

# ---------------------------------------------------------------------------------------------------- errors


class ErrorResponse(BaseModel):
    error: str = Field(description="What is wrong, for a human")
    status: int
    code: str = Field(description="Machine-readable kind: bad_frame, not_found, queue_full, ...")
    details: list[dict[str, Any]] | None = None


ERRORS = {
    400: {"model": ErrorResponse},
    404: {"model": ErrorResponse},
    413: {"model": ErrorResponse},
    422: {"model": ErrorResponse},
    503: {"model": ErrorResponse},
}
AUTH_ERRORS = {401: {"model": ErrorResponse}, 403: {"model": ErrorResponse}}

# ---------------------------------------------------------------------------------------------------- redaction
# What a reader without the API key does not see (docs/service.md, "What a public read shows"): the training
# machine's data paths and file hashes (provenance.data[].path, .sha256), the code commit (provenance.code_version),
# the per-epoch training history (training.history) and absolute store paths in error messages.

PROVENANCE_PRIVATE = ("code_version",)
PROVENANCE_DATA_PRIVATE = ("path", "sha256")
TRAINING_PRIVATE = ("history",)


def public_provenance(provenance: dict) -> dict:
    out = {k: v for k, v in provenance.items() if k not in PROVENANCE_PRIVATE}
    if isinstance(out.get("data"), list):
        out["data"] = [
            {k: v for k, v in d.items() if k not in PROVENANCE_DATA_PRIVATE} if isinstance(d, dict) else d
            for d in out["data"]
        ]
    return out


def public_training(training: dict) -> dict:
    out = {k: v for k, v in training.items() if k not in TRAINING_PRIVATE}
    if isinstance(training.get("history"), list):
        out["history_epochs"] = len(training["history"])
    return out


def scrub_paths(text: str | None, *roots) -> str | None:
    """``text`` with each of ``roots`` (absolute folders, e.g. the store's) written as ``<store>``."""
    if not text:
        return text
    for root in roots:
        resolved = root.resolve() if hasattr(root, "resolve") else root
        for form in {str(root), str(resolved)}:
            if form and form != "/":
                text = text.replace(form, "<store>")
    return text


# ---------------------------------------------------------------------------------------------------- health


class LiveResponse(BaseModel):
    live: bool = True


class ReadyVersion(BaseModel):
    model: str
    version: str
    refs: list[str] = Field(description="The model references it serves (name, name:alias)")
    # A count, not a list: with 10,000 sensors the list made readiness 190 KB (GET /v1/sensors pages them).
    sensors: int = Field(0, description="How many sensors it serves")


class ReadyResponse(BaseModel):
    ready: bool
    models: list[ReadyVersion]
    loading: list[str] = Field(description="name:version being loaded now")
    failed: list[str] = Field(
        description="name:version that could not be loaded, and 'name (unresolvable: why)' for a "
        "model whose default reference points at nothing (see GET /v1/models/{name})"
    )
    seconds_to_ready: float | None = None
    error: str | None = None


class ModelReadyResponse(BaseModel):
    name: str
    ready: bool
    version: str | None = None
    status: str


# ---------------------------------------------------------------------------------------------------- Open Inference Protocol


class InferInputTensor(BaseModel):
    name: str
    shape: list[int]
    datatype: str = Field(description="BYTES: each element is one PNG/JPEG frame, base64-encoded")
    parameters: dict[str, Any] | None = None
    data: list[Any]


class InferRequestedOutput(BaseModel):
    name: str
    parameters: dict[str, Any] | None = None


class InferRequest(BaseModel):
    id: str | None = None
    parameters: dict[str, Any] | None = Field(
        None, description='{"sensor": "<id>"} applies that sensor\'s preprocessing'
    )
    inputs: list[InferInputTensor]
    outputs: list[InferRequestedOutput] | None = None


class InferOutputTensor(BaseModel):
    name: str
    shape: list[int]
    datatype: Literal["FP32", "BYTES", "BOOL"] = "FP32"
    parameters: dict[str, Any] | None = None
    data: list[Any] = Field(description="FP32: numbers; BYTES: strings; BOOL: true/false")


class InferResponse(BaseModel):
    model_config = ConfigDict(protected_namespaces=())

    model_name: str
    model_version: str
    id: str | None = None
    parameters: dict[str, Any] | None = None
    outputs: list[InferOutputTensor]


class TensorMetadata(BaseModel):
    name: str
    datatype: str
    shape: list[int]
    parameters: dict[str, Any] | None = None


class ModelMetadataResponse(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[TensorMetadata]
    outputs: list[TensorMetadata]


class ServerMetadataResponse(BaseModel):
    name: str
    version: str
    extensions: list[str]


# ---------------------------------------------------------------------------------------------------- models


class LoadError(BaseModel):
    version: str | None = Field(
        None, description="The version that failed to load; null when the reference itself could not be resolved"
    )
    message: str
    at: float = Field(description="Unix time of the failed load")


class LoadedVersion(BaseModel):
    version: str
    refs: list[str] = Field(description="References served by this version (name, name:production, ...)")
    sensors: list[str]
    loaded_at: float | None = Field(None, description="Unix time it was loaded (an evicted adapter: null)")
    load_seconds: float | None = None
    adapters: list[str] = Field(default_factory=list, description="Calibration adapters served in its bank")
    adapter_of: str | None = Field(None, description="For an adapter version: the backbone whose bank serves it")
    resident: bool = Field(True, description="An adapter: in its bank now (else loaded again on its next frame)")


class TargetInfo(BaseModel):
    name: str
    unit: str
    range: tuple[float, float] | None = None


class VersionSummary(BaseModel):
    version: str
    created: str
    parent: str | None = None
    aliases: list[str]
    files: dict[str, str]


class ModelSummary(BaseModel):
    name: str
    versions: list[str]
    aliases: dict[str, str]
    default_version: str | None = Field(None, description="What the bare name resolves to (production, else latest)")
    # unresolvable: the default reference (production, else latest) points at a version the store does not have.
    status: Literal["ready", "loading", "failed", "not_served", "unresolvable"]
    loaded: list[LoadedVersion]
    last_error: LoadError | None = None


class ModelDetail(ModelSummary):
    version_details: list[VersionSummary]
    architecture: dict[str, Any]
    targets: list[TargetInfo]
    preprocess: dict[str, Any]
    metrics: dict[str, Any]
    provenance: dict[str, Any]
    training: dict[str, Any]
    redacted: bool = Field(
        False, description="provenance and training without data paths, hashes, code commit and history (no API key)"
    )


class PublishResponse(BaseModel):
    name: str
    version: str
    aliases: list[str]
    created: str
    parent: str | None = None
    files: dict[str, str]


class AliasRequest(BaseModel):
    version: str = Field(description='The version to point the alias at, e.g. "3"')


class AliasResponse(BaseModel):
    name: str
    alias: str
    version: str


# ---------------------------------------------------------------------------------------------------- sensors


class SensorCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: str
    model: str = Field(description="name, name:alias or name:version")
    preprocess_overrides: dict[str, Any] = Field(default_factory=dict)
    notes: str = ""
    sample_frames: list[str] | None = Field(None, description="base64 PNG/JPEG frames for a distribution-shift score")
    reference_frame: str | None = Field(
        None,
        description="base64 PNG/JPEG frame of the fingertip touching nothing: stored processed, the basis of the contact flag",
    )
    replace: bool = Field(
        False,
        description="replace an existing sensor with this id instead of refusing (409). The new model binding and "
        "every field this request gives replace the old; notes, preprocess_overrides and the reference frame it does "
        "not give are kept, and the old binding becomes previous_model (POST .../rollback undoes the replace). The "
        "answer's 'kept' lists what was kept",
    )


class ShiftScore(BaseModel):
    score: float
    level: str
    details: dict[str, Any] = Field(default_factory=dict)
    frames: int


class SensorInfo(BaseModel):
    id: str
    model: str = Field(description="The reference the sensor was registered with")
    version: str | None = Field(None, description="The version serving it now")
    wanted_version: str | None = Field(None, description="What the reference resolves to in the store")
    status: Literal["ready", "loading", "failed", "unresolvable"]
    error: str | None = None
    preprocess_overrides: dict[str, Any]
    notes: str
    created: str
    has_reference_frame: bool = Field(False, description="A no-contact frame is stored: contact is judged against it")


class SensorCreated(SensorInfo):
    shift: ShiftScore | None = Field(None, description="Distribution shift of the sample frames vs the training data")
    shift_error: str | None = None
    replaced: bool = Field(False, description="An existing sensor with this id was replaced")
    kept: list[str] | None = Field(
        None, description="With replaced: the fields kept from the existing record (those this request did not give)"
    )


# ---------------------------------------------------------------------------------------------------- predict


class PredictRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    sensor: str
    frames: list[str] = Field(description="base64 PNG/JPEG frames (raw camera frames or processed images)")


class FrameTrust(BaseModel):
    """Whether to believe one prediction (tactile.trust; docs/service.md, "Trust in every answer")."""

    ood_score: float | None = Field(
        None,
        description="Embedding distance from the training data / the held-out frames' median (about 1 in distribution)",
    )
    ood_level: Literal["in-distribution", "shifted", "far"] | None = Field(
        None, description="shifted: above the 99th percentile of held-out frames; far: above every held-out frame"
    )
    ood_reason: str | None = Field(None, description="Why ood_score is null (e.g. a checkpoint without a reference)")
    white_fraction_z: float | None = Field(
        None,
        description="The frame's white fraction in training standard deviations from the training mean; beyond 10 the level is at least shifted",
    )
    out_of_range: list[str] = Field(description="Targets predicted outside the model's declared ranges")
    contact: bool | None = Field(None, description="Is the fingertip touching anything")
    contact_basis: Literal["reference_frame", "predicted_depth"] | None = None
    contact_score: float | None = Field(
        None,
        description="reference_frame: mean change from the no-contact frame (0..1); predicted_depth: z minus the low end of its range (mm)",
    )
    contact_reason: str | None = Field(None, description="Why contact is null, or why the weaker basis was used")


class PredictResponse(BaseModel):
    sensor: str
    model: str
    version: str
    units: dict[str, str]
    predictions: list[dict[str, float]]
    trust: list[FrameTrust] = Field(description="One per prediction, same order")
    latency_ms: float
