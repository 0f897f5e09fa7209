"""FastAPI dependencies, as ``Annotated`` aliases the routers declare in their signatures."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends
from starlette.requests import HTTPConnection, Request

from model_store import ModelStore
from service.auth import check_api_key
from service.metrics import Metrics
from service.served import FrameDecoder
from service.serving_table import ServingTable
from service.settings import Settings


def get_settings(conn: HTTPConnection) -> Settings:
    return conn.app.state.settings


def get_store(conn: HTTPConnection) -> ModelStore:
    return conn.app.state.store


def get_table(conn: HTTPConnection) -> ServingTable:
    return conn.app.state.table


def get_decoder(conn: HTTPConnection) -> FrameDecoder:
    return conn.app.state.decoder


def get_metrics(conn: HTTPConnection) -> Metrics:
    return conn.app.state.metrics


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[ModelStore, Depends(get_store)]
TableDep = Annotated[ServingTable, Depends(get_table)]
DecoderDep = Annotated[FrameDecoder, Depends(get_decoder)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]


def require_api_key(request: Request, settings: SettingsDep) -> None:
    check_api_key(request, settings.api_key.get_secret_value() if settings.api_key is not None else None)


ApiKeyDep = Annotated[None, Depends(require_api_key)]
