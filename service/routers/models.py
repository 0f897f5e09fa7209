"""The models API: what the store holds, what is loaded, checkpoint uploads and alias moves."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import tempfile
from typing import Any

from fastapi import APIRouter, Request
from starlette.datastructures import UploadFile

from model_store import StoreError
from service.auth import key_is_valid
from service.bodies import expect_fields, form_text, json_body_doc, read_form, read_json
from service.deps import ApiKeyDep, SettingsDep, StoreDep, TableDep
from service.errors import ApiError, store_error
from service.schemas import (
    AUTH_ERRORS,
    ERRORS,
    AliasRequest,
    AliasResponse,
    ModelDetail,
    ModelSummary,
    PublishResponse,
    TargetInfo,
    public_provenance,
    public_training,
    scrub_paths,
)
from service.serving_table import ServingTable
from tactile.targets import target as target_def

router = APIRouter(tags=["models"])

MAX_MANIFEST_BYTES = 16 * 1024 * 1024


async def _store_call(fn, *args, upload: bool = False, root=None, **kwargs):
    try:
        return await asyncio.to_thread(fn, *args, **kwargs)
    except StoreError as e:
        raise scrubbed(
            store_error(e, upload=upload), root if root is not None else getattr(fn, "__self__", None)
        ) from None


def scrubbed(err: ApiError, store) -> ApiError:
    """``err`` without the store's absolute path in its message (``store``: the ModelStore, or None)."""
    root = getattr(store, "root", None)
    if root is not None:
        err.message = scrub_paths(err.message, root)
        err.args = (err.message,)
    return err


def _authorized(request: Request, settings) -> bool:
    return key_is_valid(request, settings.api_key.get_secret_value() if settings.api_key is not None else None)


def _public_error(error: dict | None, store) -> dict | None:
    if not error:
        return error
    return {**error, "message": scrub_paths(error.get("message"), store.root)}


def _summary(store, table: ServingTable, name: str) -> dict[str, Any]:
    """Blocking: a model's versions, aliases and serving state."""
    versions = store.versions(name)
    aliases = store.aliases(name)
    try:
        default_version = store.resolve(name).version
    except StoreError:
        default_version = None
    state = table.model_state(name)
    return {
        "name": name,
        "versions": [v.version for v in versions],
        "aliases": aliases,
        "default_version": default_version,
        "status": state["status"],
        "loaded": state["loaded"],
        "last_error": _public_error(state["last_error"], store),
        "_versions": versions,
    }


def _describe_checkpoint(manifest: dict, authorized: bool = True) -> dict[str, Any]:
    ckpt = manifest.get("checkpoint") if isinstance(manifest.get("checkpoint"), dict) else {}
    targets_section = ckpt.get("targets") or {}
    ranges = targets_section.get("ranges") or {}
    targets = []
    for t in targets_section.get("names") or []:
        try:
            unit = target_def(t).unit
        except ValueError:
            unit = "?"
        rng = ranges.get(t)
        targets.append(TargetInfo(name=t, unit=unit, range=tuple(rng) if rng else None))
    architecture = {k: ckpt.get(k) for k in ("arch", "config", "pretrained", "lora_merged") if k in ckpt}
    return {
        "architecture": architecture,
        "targets": targets,
        "preprocess": ckpt.get("preprocess") or {},
        "metrics": ckpt.get("metrics") or {},
        "provenance": (ckpt.get("provenance") or {}) if authorized else public_provenance(ckpt.get("provenance") or {}),
        "training": (ckpt.get("training") or {}) if authorized else public_training(ckpt.get("training") or {}),
        "redacted": not authorized,
    }


@router.get("/v1/models", response_model=list[ModelSummary])
async def list_models(store: StoreDep, table: TableDep):
    """Every model in the store with its versions, aliases and what is loaded."""

    def collect():
        out = []
        for name in store.list_models():
            try:
                s = _summary(store, table, name)
            except StoreError:
                continue  # removed while listing
            s.pop("_versions")
            out.append(s)
        return out

    return await _store_call(collect, root=store)


@router.get("/v1/models/{name}", response_model=ModelDetail, responses=ERRORS)
async def get_model(
    name: str, request: Request, store: StoreDep, table: TableDep, settings: SettingsDep, version: str | None = None
):
    """Versions, aliases, architecture, targets with units, metrics and provenance (of ``version``, default: the
    version the bare name resolves to), the loaded versions, status and the last load error. Without the API key,
    the provenance's data paths, file hashes and code commit and the training history are left out
    (``redacted: true``; docs/service.md)."""
    s = await _store_call(_summary, store, table, name, root=store)
    versions = s.pop("_versions")
    chosen = version or s["default_version"] or (s["versions"][-1] if s["versions"] else None)
    info = next((v for v in versions if v.version == chosen), None)
    if info is None:
        if chosen is None:
            raise ApiError(404, f"model {name!r} has no versions", code="not_found")
        raise ApiError(404, f"model {name!r} has no version {chosen!r}")
    s["version_details"] = [
        {"version": v.version, "created": v.created, "parent": v.parent, "aliases": v.aliases, "files": v.files}
        for v in versions
    ]
    s.update(_describe_checkpoint(info.manifest, authorized=_authorized(request, settings)))
    return s


_UPLOAD_DOC = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file", "manifest"],
                    "properties": {
                        "file": {"type": "string", "format": "binary", "description": "model.safetensors"},
                        "manifest": {
                            "type": "string",
                            "format": "binary",
                            "description": "manifest.json (file or text)",
                        },
                        "aliases": {
                            "type": "string",
                            "description": "comma-separated aliases to point at it (default: latest)",
                        },
                        "parent": {"type": "string", "description": "version or reference it was fine-tuned from"},
                    },
                }
            }
        },
    }
}


_UPLOAD_FIELDS = {
    "file": "model.safetensors (a file)",
    "manifest": "manifest.json (a file or text)",
    "aliases": "comma-separated aliases (text; default latest)",
    "parent": "the version it was fine-tuned from (text)",
}


@router.post(
    "/v1/models/{name}/versions",
    status_code=201,
    response_model=PublishResponse,
    responses={**ERRORS, **AUTH_ERRORS, 409: {"model": dict}},
    openapi_extra=_UPLOAD_DOC,
)
async def upload_version(
    name: str, request: Request, _: ApiKeyDep, store: StoreDep, table: TableDep, settings: SettingsDep
):
    """Publish a checkpoint (multipart: ``file`` = model.safetensors, ``manifest`` = manifest.json) as the next version
    of ``name``, through the store's verification (hashes, safetensors only, the model is rebuilt and shapes checked)."""
    from tactile.checkpoint import validate_checkpoint

    if "multipart/form-data" not in request.headers.get("content-type", ""):
        raise ApiError(
            415,
            "upload a checkpoint as multipart/form-data with fields 'file' and 'manifest'",
            code="unsupported_media_type",
        )
    form = await read_form(request, max_files=2, max_fields=8)
    try:
        expect_fields(form, _UPLOAD_FIELDS)
        weights = form.getlist("file")
        if len(weights) != 1 or not isinstance(weights[0], UploadFile):
            raise ApiError(
                422, "multipart field 'file' (model.safetensors) is required, once, as a file", code="validation_error"
            )
        manifest = await _read_manifest_field(form)
        aliases_text = form_text(form, "aliases")
        aliases = (
            ("latest",) if aliases_text is None else tuple(a.strip() for a in aliases_text.split(",") if a.strip())
        )
        parent = form_text(form, "parent")
        tmp_path = await asyncio.to_thread(_spool_to_disk, weights[0])
        try:
            info = await _store_call(
                store.publish,
                name,
                tmp_path,
                manifest,
                parent=parent,
                aliases=aliases,
                validate=validate_checkpoint,
                upload=True,
            )
        finally:
            os.unlink(tmp_path)
    finally:
        await form.close()
    table.poke()
    return PublishResponse(
        name=info.name,
        version=info.version,
        aliases=info.aliases,
        created=info.created,
        parent=info.parent,
        files=info.files,
    )


async def _read_manifest_field(form) -> dict:
    parts = form.getlist("manifest")
    if len(parts) != 1:
        raise ApiError(
            422,
            "multipart field 'manifest' (manifest.json, as a file or text) is required, once",
            code="validation_error",
        )
    part = parts[0]
    raw = await part.read(MAX_MANIFEST_BYTES + 1) if isinstance(part, UploadFile) else part.encode("utf-8")
    if len(raw) > MAX_MANIFEST_BYTES:
        raise ApiError(413, f"manifest is larger than {MAX_MANIFEST_BYTES} bytes", code="too_large")
    try:
        manifest = json.loads(raw)
    except (ValueError, RecursionError) as e:
        raise ApiError(400, f"manifest is not valid JSON: {e}", code="bad_json") from None
    if not isinstance(manifest, dict):
        raise ApiError(400, "manifest must be a JSON object", code="bad_json")
    return manifest


def _spool_to_disk(upload: UploadFile) -> str:
    fd, path = tempfile.mkstemp(prefix="tactile-upload-", suffix=".safetensors")
    with os.fdopen(fd, "wb") as out:
        upload.file.seek(0)
        shutil.copyfileobj(upload.file, out, 1 << 20)
    return path


@router.put(
    "/v1/models/{name}/aliases/{alias}",
    response_model=AliasResponse,
    responses={**ERRORS, **AUTH_ERRORS},
    openapi_extra=json_body_doc(AliasRequest),
)
async def set_alias(name: str, alias: str, request: Request, _: ApiKeyDep, store: StoreDep, table: TableDep):
    """Point ``alias`` (e.g. production) of ``name`` at a version; served after the next reload (immediately)."""
    body = await read_json(request, AliasRequest)
    await _store_call(store.set_alias, name, alias, body.version)
    table.poke()
    return AliasResponse(name=name, alias=alias, version=body.version)
