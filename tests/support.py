"""Shared helpers of the test suite (and of the benchmarks and reliability scripts): tiny real checkpoints,
synthetic TacTip-like frames, settings for a test service, and ways to run one (in process, or a real uvicorn
server in a thread). Holds no tests; nothing in the service imports it.

The checkpoints are real (built by ``tactile.models``, saved by ``tactile.checkpoint.save_checkpoint``, with a
distribution-shift reference), just small and untrained.
"""

from __future__ import annotations

import base64
import json
import socket
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import uvicorn
from fastapi.testclient import TestClient

from service.app import create_app
from service.cli import uvicorn_config
from service.settings import Settings
from tactile.frames import encode_png
from tactile.targets import DEFAULT_TARGET_NAMES

RANGES = {
    "z": (0.0, 5.0),
    "Rx": (-15.0, 15.0),
    "Ry": (-15.0, 15.0),
    "Fx": (-2.0, 2.0),
    "Fy": (-2.0, 2.0),
    "Fz": (0.0, 10.0),
}


def tip_image(rng: np.random.Generator, side: int = 64) -> np.ndarray:
    """A grey frame with a bright disc of dots, roughly what a TacTip camera sees."""
    img = np.full((side, side), 40, np.uint8)
    yy, xx = np.mgrid[:side, :side]
    c = side / 2 + rng.normal(0, side / 32, 2)
    img[(yy - c[0]) ** 2 + (xx - c[1]) ** 2 < (side * 0.42) ** 2] = 90
    for _ in range(side // 2):
        y, x = rng.integers(side // 8, side - side // 8, 2)
        img[max(0, y - 1) : y + 2, max(0, x - 1) : x + 2] = 230
    noise = rng.integers(0, 12, img.shape, dtype=np.uint8)
    return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def frames(n: int, side: int = 64, seed: int = 0) -> list[bytes]:
    rng = np.random.default_rng(seed)
    return [encode_png(tip_image(rng, side)) for _ in range(n)]


def make_checkpoint(out_dir: str | Path, arch: str = "simple_cnn", size: int = 32, seed: int = 0, **config) -> Path:
    """A small untrained checkpoint folder (model.safetensors + manifest.json) with a shift reference."""
    import torch

    from tactile.checkpoint import CheckpointMeta, save_checkpoint
    from tactile.models import create_model
    from tactile.predictor import Predictor
    from tactile.preprocess import PreprocessParams, preprocess
    from tactile.targets import TargetSpec

    torch.manual_seed(seed)
    if arch == "simple_cnn":
        config = {"image_size": size, "filters": 4, "fc_units": 16, **config}
    else:
        config = {"image_size": size, **config}
    model = create_model(arch, num_targets=len(DEFAULT_TARGET_NAMES), **config).eval()
    meta = CheckpointMeta(
        arch=arch,
        config=dict(model.config),
        preprocess=PreprocessParams(size=size, thresh=(11, -5)),
        targets=TargetSpec(names=DEFAULT_TARGET_NAMES, ranges=RANGES),
        provenance={"data": [], "note": "untrained test checkpoint", "seed": seed},
        metrics={"val_mae": {t: None for t in DEFAULT_TARGET_NAMES}},
    )
    rng = np.random.default_rng(seed)
    imgs = np.stack([preprocess(tip_image(rng), meta.preprocess) for _ in range(24)])
    reference = Predictor(model, meta).build_reference(imgs[:16], imgs[16:])
    meta = meta.model_copy(update={"reference": reference})
    return save_checkpoint(model, meta, out_dir)


def bad_frames(height: int = 480, width: int = 640, seed: int = 0) -> dict[str, bytes]:
    """Frames no tactile model should answer with confidence, as PNG bytes at a camera's size: all black, all white,
    uniform noise and a phone-like colour photo (a smooth gradient with shapes and text)."""
    import cv2

    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:height, :width]
    photo = np.stack([xx * 255.0 / width, yy * 255.0 / height, np.full((height, width), 128.0)], -1).astype(np.uint8)
    cv2.circle(photo, (width // 3, height // 2 - 40), height // 6, (20, 200, 40), -1)
    cv2.rectangle(photo, (width * 3 // 5, height // 5), (width * 7 // 8, height * 3 // 5), (230, 30, 30), -1)
    cv2.putText(photo, "HELLO", (width // 6, height * 7 // 8), cv2.FONT_HERSHEY_SIMPLEX, 3, (255, 255, 255), 6)
    return {
        "black": encode_png(np.zeros((height, width), np.uint8)),
        "white": encode_png(np.full((height, width), 255, np.uint8)),
        "noise": encode_png(rng.integers(0, 256, (height, width), dtype=np.uint8)),
        "photo": encode_png(photo),
    }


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

    def __enter__(self) -> LiveServer:
        import httpx

        self.thread.start()
        wait_for(lambda: self.server.started, 20, what="uvicorn start")
        wait_for(lambda: httpx.get(self.http + "/v2/health/ready").status_code == 200, 30, what="ready")
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(20)
        self.sock.close()


def stalled_watch_socket(host: str, port: int) -> socket.socket:
    """A ``/v1/watch`` socket that completes its handshake and then never reads: the kernel's receive buffer is
    tiny, so the server's writes back up within a few messages. Raises RuntimeError when the upgrade is refused."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
    sock.connect((host, port))
    key = base64.b64encode(b"0123456789abcdef").decode()
    sock.sendall(
        (
            f"GET /v1/watch HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)
    if not head.startswith(b"HTTP/1.1 101"):
        sock.close()
        raise RuntimeError(f"/v1/watch refused the stalled viewer: {head[:200]!r}")
    return sock
