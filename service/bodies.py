"""Reading request bodies by hand (JSON or multipart on one endpoint), with 4xx errors that say what is wrong.

Mutating endpoints read their body only after the API key was checked, so an unauthenticated client cannot make the
service parse (or spool to disk) a large upload, and always gets its 401/403 first.
"""

from __future__ import annotations

import json
from typing import TypeVar

from pydantic import BaseModel, ValidationError
from starlette.datastructures import FormData, UploadFile
from starlette.exceptions import HTTPException
from starlette.requests import Request

from service.errors import ApiError

M = TypeVar("M", bound=BaseModel)


def content_kind(request: Request) -> str:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype.startswith("multipart/form-data"):
        return "multipart"
    if ctype in ("application/json", "") or ctype.endswith("+json"):
        return "json"
    raise ApiError(
        415,
        f"unsupported Content-Type {ctype!r}: send application/json or multipart/form-data",
        code="unsupported_media_type",
    )


def validation_error(e: ValidationError, where: str = "body") -> ApiError:
    details = [{"loc": [where, *map(str, err["loc"])], "msg": err["msg"], "type": err["type"]} for err in e.errors()]
    summary = "; ".join(f"{'.'.join(d['loc'])}: {d['msg']}" for d in details[:5])
    err = ApiError(422, f"invalid request: {summary}", code="validation_error")
    err.details = details
    return err


async def read_json(request: Request, model: type[M]) -> M:
    raw = await request.body()
    if not raw.strip():
        raise ApiError(400, "the request body is empty; expected a JSON object", code="bad_json")
    try:
        data = json.loads(raw)
    except (ValueError, RecursionError) as e:
        raise ApiError(400, f"the request body is not valid JSON: {e}", code="bad_json") from None
    if not isinstance(data, dict):
        raise ApiError(400, f"the request body must be a JSON object, got {type(data).__name__}", code="bad_json")
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise validation_error(e) from None


async def read_form(request: Request, *, max_files: int, max_fields: int = 16) -> FormData:
    try:
        return await request.form(max_files=max_files, max_fields=max_fields)
    except HTTPException as e:
        detail = str(e.detail)
        if e.status_code in (408, 413, 503):  # body timeout, size limit, in-flight budget: the door's own answers
            raise
        if "Too many files" in detail:
            raise ApiError(413, f"too many files in one request: {detail}", code="too_large") from None
        if "Too many fields" in detail:
            raise ApiError(413, f"too many form fields: {detail}", code="too_large") from None
        raise ApiError(400, f"malformed multipart body: {detail}", code="bad_multipart") from None


def _given(form: FormData) -> str:
    names = sorted({k for k, _ in form.multi_items()})
    return f"this form has {names}" if names else "this form has no fields"


def expect_fields(form: FormData, expected: dict[str, str]) -> None:
    """422 for a part whose name is not in ``expected`` (name -> what it holds), naming every expected field:
    a misspelt field would otherwise be ignored and the request fail later, or worse, succeed without it."""
    unknown = sorted({k for k, _ in form.multi_items()} - set(expected))
    if unknown:
        listing = "; ".join(f"{k!r}: {v}" for k, v in expected.items())
        raise ApiError(422, f"unknown multipart field(s) {unknown}; the fields are {listing}", code="validation_error")


def form_text(form: FormData, field: str, *, required: bool = False, limit: int = 1 << 20) -> str | None:
    values = form.getlist(field)
    if not values:
        if required:
            raise ApiError(422, f"multipart field {field!r} is required ({_given(form)})", code="validation_error")
        return None
    if len(values) > 1:
        raise ApiError(
            422, f"multipart field {field!r} was given {len(values)} times; give it once", code="validation_error"
        )
    value = values[0]
    if isinstance(value, UploadFile):
        raise ApiError(422, f"multipart field {field!r} must be a text field, not a file", code="validation_error")
    if len(value) > limit:
        raise ApiError(413, f"multipart field {field!r} is longer than {limit} characters", code="too_large")
    return value


async def form_files(form: FormData, field: str, max_bytes: int) -> list[bytes]:
    """Every part named ``field`` as bytes (files; text parts are taken as their UTF-8 bytes)."""
    out = []
    for i, part in enumerate(form.getlist(field)):
        if isinstance(part, UploadFile):
            if part.size is not None and part.size > max_bytes:
                raise ApiError(413, f"{field}[{i}] is {part.size} bytes; the limit is {max_bytes}", code="too_large")
            out.append(await part.read(max_bytes + 1))
        else:
            out.append(part.encode("utf-8"))
    return out


def json_body_doc(model: type[BaseModel], multipart: dict | None = None) -> dict:
    """OpenAPI ``requestBody`` for a hand-read body (so the schema, and fuzzers using it, still see it)."""
    content = {"application/json": {"schema": model.model_json_schema()}}
    if multipart is not None:
        content["multipart/form-data"] = {"schema": multipart}
    return {"requestBody": {"required": True, "content": content}}
