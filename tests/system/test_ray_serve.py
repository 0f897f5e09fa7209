"""tactile-serve on Ray Serve (service/ray_serve.py): two replicas of the app behind Ray's proxy, on a local Ray
(``num_cpus=2``) shared by the module. What a replica is, what every response says about it, that a stream works
through the proxy, that a version published through one replica reaches both, and that a killed replica's stream
closes with a clear code and the client reconnects and counts its lost frames."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

pytest.importorskip("ray.serve", reason="Ray Serve is the optional extra: pip install -e '.[ray]'")

import httpx
from fastapi import WebSocket  # module level: the stand-in routes' annotations are strings (future import)
from websockets.sync.client import connect

from support import AUTH, SENSORS, build_default_model, frames, make_checkpoint, make_settings, wait_for

pytestmark = pytest.mark.timeout(240)

FR = frames(4)
POLL_S = 0.5  # the replicas' TACTILE_RELOAD_POLL_S


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_app(tmp_path_factory):
    import ray
    from ray import serve

    from service import ray_serve

    if ray.is_initialized():
        pytest.skip("a Ray is already initialised in this process; this module starts its own")
    tmp = tmp_path_factory.mktemp("ray")
    settings = make_settings(
        tmp, build_default_model(tmp / "default"), port=_free_port(), reload_poll_s=POLL_S, preprocess_threads=1
    )
    try:
        ray_serve.deploy(settings, replicas=2, replica_cpus=0.5, num_cpus=2, log_to_driver=False)
        base = f"http://127.0.0.1:{settings.port}"
        wait_for(lambda: _get(base + "/v2/health/ready") == 200, 120, 0.2, "ready through the proxy")
        yield base, settings
    finally:
        serve.shutdown()
        ray.shutdown()


def _when(fn, ok):
    """A wait_for predicate: ``fn()``'s value once ``ok`` holds for it."""

    def predicate():
        value = fn()
        return value if ok(value) else None

    return predicate


def _get(url: str) -> int | None:
    try:
        return httpx.get(url, timeout=5).status_code
    except httpx.HTTPError:
        return None


def _replicas_seen(base: str, n: int = 40) -> dict[str, int]:
    seen: dict[str, int] = {}
    with httpx.Client(timeout=10) as c:
        for _ in range(n):
            r = c.get(base + "/v2/health/ready")
            rid = r.headers["x-tactile-replica"]
            seen[rid] = seen.get(rid, 0) + 1
    return seen


def test_two_replicas_answer_with_their_own_ids(ray_app):
    base, _ = ray_app
    seen = wait_for(_when(lambda: _replicas_seen(base), lambda s: len(s) == 2), 60, 0.5, "two replicas")
    assert all(rid and ":" not in rid for rid in seen)  # Ray's replica ids, not the hostname:pid of a plain process
    # Every response carries it, errors too (a 404 from the app, a 401 from the key check).
    r = httpx.get(base + "/v1/sensors/no_such_tip")
    assert r.status_code == 404 and r.headers["x-tactile-replica"] in seen
    r = httpx.post(base + "/v1/sensors", json={"id": "x", "model": "default"})
    assert r.status_code == 401 and r.headers["x-tactile-replica"] in seen


def test_a_stream_through_the_proxy(ray_app):
    base, _ = ray_app
    ws_base = base.replace("http", "ws", 1)
    with connect(f"{ws_base}/v1/stream?sensor={SENSORS[0]}", max_size=None, open_timeout=30) as ws:
        answers = []
        for f in FR:  # one at a time: a socket's buffer drops its oldest frames when they come faster
            ws.send(f)
            answers.append(json.loads(ws.recv(timeout=30)))
        assert ws.response.headers["x-tactile-replica"] == answers[0]["replica"]
    assert [a["seq"] for a in answers] == list(range(len(FR)))
    assert all("error" not in a and a["sensor"] == SENSORS[0] for a in answers)
    assert answers[0]["replica"] and all("replica" not in a for a in answers[1:])  # the first message says it
    # A hand socket too: the framing of tactile_client, answers per sensor.
    from tactile_client.framing import pack

    with connect(f"{ws_base}/v1/stream", max_size=None, open_timeout=30) as ws:
        for s in SENSORS:
            ws.send(pack(s, FR[0]))
        hand = [json.loads(ws.recv(timeout=30)) for _ in SENSORS]
    assert sorted(a["sensor"] for a in hand) == sorted(SENSORS) and all("error" not in a for a in hand)
    assert hand[0]["replica"]


def _serving(base: str, sensor: str, n: int = 30) -> dict[str, str]:
    """replica id -> the version it answered ``sensor``'s frame with."""
    out: dict[str, str] = {}
    with httpx.Client(timeout=30) as c:
        for _ in range(n):
            r = c.post(base + "/v1/predict", data={"sensor": sensor}, files=[("frames", ("f.png", FR[0], "image/png"))])
            assert r.status_code == 200, r.text
            out[r.headers["x-tactile-replica"]] = r.json()["version"]
    return out


def test_a_version_published_through_one_replica_reaches_both(ray_app, tmp_path):
    base, _ = ray_app
    before = wait_for(_when(lambda: _serving(base, SENSORS[1]), lambda s: len(s) == 2), 60, 0.2, "both serving")
    assert set(before.values()) == {"1"}
    ckpt = make_checkpoint(tmp_path / "v2", seed=7)
    files = {
        "file": ("model.safetensors", (ckpt / "model.safetensors").read_bytes(), "application/octet-stream"),
        "manifest": ("manifest.json", (ckpt / "manifest.json").read_text(), "application/json"),
    }
    r = httpx.post(
        base + "/v1/models/default/versions", files=files, data={"aliases": "latest,production"}, headers=AUTH
    )
    assert r.status_code == 201, r.text
    publisher, t0 = r.headers["x-tactile-replica"], time.monotonic()
    # The publishing replica reloads at once; the other at its next poll of the store (then loads and warms it).
    after = wait_for(
        _when(lambda: _serving(base, SENSORS[1], 10), lambda s: len(s) == 2 and set(s.values()) == {"2"}),
        POLL_S + 10,
        0.05,
        "both replicas on version 2",
    )
    took = time.monotonic() - t0
    print(f"version 2 served by both replicas {took:.2f} s after the publish (reload poll {POLL_S} s)")
    assert publisher in after and took < POLL_S + 10
    # A sensor registered through one replica is served by both.
    r = httpx.post(base + "/v1/sensors", json={"id": "ray_tip", "model": "default"}, headers=AUTH)
    assert r.status_code == 201, r.text
    wait_for(_when(lambda: _serving_ok(base, "ray_tip"), lambda s: len(s) == 2), POLL_S + 10, 0.05, "ray_tip on both")


def _serving_ok(base: str, sensor: str) -> set[str]:
    ok = set()
    with httpx.Client(timeout=30) as c:
        for _ in range(10):
            r = c.post(base + "/v1/predict", data={"sensor": sensor}, files=[("frames", ("f.png", FR[0], "image/png"))])
            if r.status_code == 200:
                ok.add(r.headers["x-tactile-replica"])
    return ok


def _replica_pid(replica: str) -> int:
    from service.ray_serve import replica_pids

    pids = replica_pids()
    assert replica in pids, f"no live actor for replica {replica} among {sorted(pids)}"
    return pids[replica]


def test_a_killed_replicas_stream_closes_and_the_client_reconnects(ray_app):
    from tactile_client import TactileClient
    from websockets.exceptions import ConnectionClosed

    base, _ = ray_app
    ws_base = base.replace("http", "ws", 1)
    wait_for(lambda: len(_replicas_seen(base, 20)) == 2, 60, 0.5, "two replicas before the kill")
    # A raw socket, to see the close code, and the client's stream, to see the reconnect, on the same replica.
    raw = connect(f"{ws_base}/v1/stream?sensor={SENSORS[0]}", max_size=None, open_timeout=30).__enter__()
    raw.send(FR[0])
    victim = json.loads(raw.recv(timeout=30))["replica"]
    client = TactileClient(base)
    # Until a client stream lands on the same replica as the raw socket. A stream that lands on the other one is
    # held open: Ray's router sends a new request to the less loaded replica when it knows their queues, so
    # closing each miss could send every retry to the same other replica (seen once with the box loaded).
    missed, landed = [], False
    for _ in range(20):
        s = client.stream(SENSORS[0]).__enter__()
        s.send(FR[0])
        first = s.recv(timeout=30)
        if first is not None and first.raw.get("replica") == victim:
            landed = True
            break
        missed.append(s)
    for m in missed:  # they have done their part once the search ends
        m.close()
    if not landed:
        pytest.fail(f"no client stream landed on replica {victim}")
    try:  # (not `with s`: entering a stream again opens another socket)
        os.kill(_replica_pid(victim), signal.SIGKILL)
        t_kill = time.monotonic()
        s.send(FR[1])  # most likely in flight when the proxy closes the socket: then counted lost
        with pytest.raises(ConnectionClosed) as closed:
            raw.recv(timeout=30)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1012, closed.value
        assert "replica" in closed.value.rcvd.reason
        # The client's socket closed the same way; it reconnects (the proxy routes it to a live replica) and goes
        # on. Frames in flight at the drop are counted lost, never silently missing.
        answers = []
        deadline = time.monotonic() + 60
        while len(answers) < 3 and time.monotonic() < deadline:
            s.send(FR[1])
            a = s.recv(timeout=10)
            if a is not None and a.ok:
                answers.append(a)
        assert len(answers) == 3, "no answers after the reconnect"
        assert s.reconnects >= 1
        c = s.counts[SENSORS[0]]
        assert c.in_flight == 0 and c.answered + c.dropped + c.lost == c.sent, c
        # Through the proxy the service stays ready: the other replica answers.
        assert all(_get(base + "/v2/health/ready") == 200 for _ in range(5))
        assert time.monotonic() - t_kill < 60
    finally:
        s.close()
    raw.close()
    # Ray replaces the killed replica: two replicas answer again, one of them new.
    seen = wait_for(_when(lambda: _replicas_seen(base, 20), lambda s: len(s) == 2), 90, 0.5, "two replicas again")
    assert victim not in seen


def test_the_serve_config_file_is_valid_and_builds_this_application():
    import yaml
    from ray.serve.schema import ServeDeploySchema

    from service import ray_serve

    root = Path(__file__).resolve().parents[2]
    config = ServeDeploySchema.model_validate(yaml.safe_load((root / "docker" / "ray-serve.yaml").read_text()))
    (app,) = config.applications
    assert app.import_path == "service.ray_serve:build" and app.route_prefix == "/"
    (dep,) = app.deployments
    assert dep.name == ray_serve.DEPLOYMENT and dep.max_ongoing_requests == ray_serve.MAX_ONGOING_REQUESTS
    assert {k: dep.autoscaling_config[k] for k in ray_serve.AUTOSCALING} == ray_serve.AUTOSCALING
    assert ray_serve.build(app.args) is not None  # the builder accepts the file's settings
    with pytest.raises(Exception, match="reload_poll_s"):
        ray_serve.build({**app.args, "reload_poll_s": -1})
    # The compose file: a head and a worker, the same store volume and the proxy callback on both.
    compose = yaml.safe_load((root / "docker" / "compose.ray.yaml").read_text())
    head, worker = compose["services"]["ray-head"], compose["services"]["ray-worker"]
    for node in (head, worker):
        assert "tactile-store:/store" in node["volumes"]
        assert node["environment"]["RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH"] == ray_serve.PROXY_CALLBACK
    assert "serve deploy docker/ray-serve.yaml" in head["command"] and "ray-head:6379" in worker["command"]


def test_the_proxy_middleware_closes_an_orphaned_stream_and_names_its_own_answers():
    """ReplicaLossMiddleware on stand-in apps: what Ray's proxy does when a replica dies (the socket's ASGI call
    ends with no close) and when it answers a request itself (no x-tactile-replica)."""
    from fastapi import FastAPI
    from fastapi.responses import PlainTextResponse
    from fastapi.testclient import TestClient
    from starlette.websockets import WebSocketDisconnect

    from service.ray_serve import CLOSE_REPLICA_LOST, proxy_middlewares

    app = FastAPI()

    @app.websocket("/orphaned")
    async def orphaned(ws: WebSocket):
        await ws.accept()
        await ws.send_text("one answer")  # then the replica is gone: no close frame

    @app.websocket("/closed")
    async def closed(ws: WebSocket):
        await ws.accept()
        await ws.close(1000)

    @app.get("/proxy-error")
    async def proxy_error():
        return PlainTextResponse("Internal Server Error", status_code=500)

    @app.get("/replica")
    async def replica():
        return PlainTextResponse("ok", headers={"x-tactile-replica": "r1"})

    for m in proxy_middlewares():
        app.add_middleware(m.cls, *m.args, **m.kwargs)
    with TestClient(app) as c:
        with c.websocket_connect("/orphaned") as ws:
            assert ws.receive_text() == "one answer"
            close = ws.receive()
        assert close["type"] == "websocket.close" and close["code"] == CLOSE_REPLICA_LOST == 1012
        assert "replica" in close["reason"]
        with pytest.raises(WebSocketDisconnect) as e, c.websocket_connect("/closed") as ws:
            ws.receive_text()
        assert e.value.code == 1000  # a socket the app closed keeps its own code
        assert c.get("/proxy-error").headers["x-tactile-replica"] == "proxy"
        assert c.get("/replica").headers.get_list("x-tactile-replica") == ["r1"]
