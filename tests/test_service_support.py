"""Shared helpers of the service tests (imported by the other tests/test_service_*.py files; holds no tests)."""

from __future__ import annotations

import base64
import json
import socket
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import uvicorn
from fastapi.testclient import TestClient

from service.app import create_app
from service.cli import uvicorn_config
from service.settings import Settings
from service.testing import make_checkpoint

KEY = "svc-test-key-5b8e1c"
AUTH = {"Authorization": f"Bearer {KEY}"}
SENSORS = ["sim_tip_0", "sim_tip_1", "sim_tip_2"]


def build_default_model(folder: Path) -> Path:
    """A folder shaped like service/default_model/: checkpoint + sensors.json."""
    ckpt = make_checkpoint(folder)
    (ckpt / "sensors.json").write_text(json.dumps([{"id": s, "model": "default", "notes": "test"} for s in SENSORS]))
    return ckpt


def make_settings(tmp_path: Path, default_dir: Path, **kw) -> Settings:
    base = dict(
        store=tmp_path / "store",
        default_model_dir=default_dir,
        shipped_models={},  # only the test's default model: tests count sensors and models
        api_key=KEY,
        reload_poll_s=0.05,
        unload_grace_s=0.2,
        max_batch_wait_ms=1.0,
        log_json=True,
    )
    base.update(kw)
    return Settings(**base)


def wait_for(predicate, timeout: float = 15.0, interval: float = 0.02, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def wait_ready(client: TestClient, timeout: float = 30.0) -> None:
    wait_for(lambda: client.get("/v2/health/ready").status_code == 200, timeout, what="/v2/health/ready == 200")


@contextmanager
def running(settings: Settings, ready: bool = True):
    app = create_app(settings)
    with TestClient(app) as client:
        if ready:
            wait_ready(client)
        yield client


def b64(frames: list[bytes]) -> list[str]:
    return [base64.b64encode(f).decode() for f in frames]


def served_version(client: TestClient, sensor: str) -> str | None:
    r = client.get(f"/v1/sensors/{sensor}")
    return r.json().get("version") if r.status_code == 200 else None


class LiveServer:
    """The app under a real uvicorn on 127.0.0.1 (random port), in a thread of this process."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.app = create_app(settings)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        config = uvicorn_config(self.app, settings)
        config.log_config = None
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    @property
    def http(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def __enter__(self) -> "LiveServer":
        import httpx

        self.thread.start()
        wait_for(lambda: self.server.started, 20, what="uvicorn start")
        wait_for(lambda: httpx.get(self.http + "/v2/health/ready").status_code == 200, 30, what="ready")
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(20)
        self.sock.close()
