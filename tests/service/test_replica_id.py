"""Which replica answered: ``x-tactile-replica`` on every HTTP response and the ``replica`` field of a stream's first
message, for the plain service (``hostname:pid``; under Ray Serve, Ray's replica id: tests/system/test_ray_serve.py).
And the plain path never imports ray."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest

from service.cli import main
from support import SENSORS, build_default_model, frames, make_settings, running


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replica")
    with running(make_settings(tmp, build_default_model(tmp / "default"))) as c:
        yield c


def test_every_http_response_names_the_replica(client):
    me = f"{socket.gethostname()}:{os.getpid()}"
    for method, path, kw in [
        ("get", "/v2/health/ready", {}),
        ("get", "/v1/sensors/no_such_tip", {}),  # 404
        ("post", "/v1/sensors", {"json": {"id": "x", "model": "default"}}),  # 401: no key
        ("post", "/v1/predict", {"data": {"sensor": SENSORS[0]}, "files": [("frames", ("f.png", b"x", "image/png"))]}),
        ("get", "/no/such/route", {}),
        ("get", "/metrics", {}),
    ]:
        r = getattr(client, method)(path, **kw)
        assert r.headers.get("x-tactile-replica") == me, (path, r.status_code, dict(r.headers))


def test_the_first_stream_message_names_the_replica(client):
    me = f"{socket.gethostname()}:{os.getpid()}"
    fr = frames(3)
    with client.websocket_connect(f"/v1/stream?sensor={SENSORS[0]}") as ws:
        answers = []
        for f in fr:
            ws.send_bytes(f)
            answers.append(ws.receive_json())
    assert answers[0]["replica"] == me and [a["seq"] for a in answers] == [0, 1, 2]
    assert all("replica" not in a for a in answers[1:])
    # An error first (an unknown sensor on a hand socket) carries it as well.
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_bytes(bytes([7]) + b"unknown" + fr[0])
        first = ws.receive_json()
    assert first["code"] == "not_found" and first["replica"] == me


def test_the_plain_path_never_imports_ray(tmp_path):
    code = (
        "import sys\n"
        "from service.app import create_app\n"
        "import service.cli\n"
        "create_app()\n"
        "assert not [m for m in sys.modules if m == 'ray' or m.startswith('ray.')], 'ray imported'\n"
    )
    env = {**os.environ, "TACTILE_STORE": str(tmp_path / "store")}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--replicas", "2"], "need --ray"),
        (["--address", "auto"], "need --ray"),
        (["--ray", "--replicas", "0"], "positive number or 'auto'"),
        (["--ray", "--replicas", "two"], "positive number or 'auto'"),
        (["--ray", "--replica-cpus", "0"], "must be positive"),
    ],
)
def test_ray_flags_are_checked(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err
