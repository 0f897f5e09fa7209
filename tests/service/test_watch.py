"""The live view's read-only mirror, ``WS /v1/watch``, and the ``/ui`` routes, through the real app (a real uvicorn
in a thread where timing or back-pressure matters, the in-process TestClient elsewhere)."""

from __future__ import annotations

import asyncio
import base64
import copy
import hashlib
import json
import re
import socket
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import websockets
from starlette.websockets import WebSocketDisconnect

from model_store import ModelStore
from service.rig import build_fingertips, stream
from service.routers.ui import FILES
from support import (
    AUTH,
    KEY,
    LiveServer,
    b64,
    frames,
    make_checkpoint,
    make_settings,
    running,
    stalled_watch_socket,
    wait_for,
)
from tactile.checkpoint import validate_checkpoint
from tactile.frames import decode_frame

pytestmark = pytest.mark.usefixtures("no_tactile_env")

FR = frames(4, seed=21)
UI = Path(__file__).resolve().parents[2] / "service" / "ui"


@pytest.fixture(scope="module")
def hand():
    """Two simulated fingertips' frames (rendered once: the simulated hand takes seconds to build)."""
    built = build_fingertips(["sim_tip_0", "sim_tip_1"], frames_per_loop=6, sim_seed=0, n_hand=5)
    return lambda *ids: [copy.deepcopy(t) for t in built if t.sensor in ids]  # fresh counters for each run


async def _next_item(ws, sensor: str, timeout: float = 10.0, want=lambda item: True) -> dict:
    """The next watch item of ``sensor`` that ``want`` accepts."""
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"no watch item of {sensor} within {timeout} s")
        msg = json.loads(await asyncio.wait_for(ws.recv(), left))
        assert msg["type"] == "predictions", msg
        for item in msg["items"]:
            if item["sensor"] == sensor and want(item):
                return item


def _processed(server: LiveServer, frame: bytes) -> np.ndarray:
    """``frame`` as the served default model sees it (its preprocessing, no sensor overrides in these tests)."""
    version = server.app.state.table.snapshot.models[("default", "1")]
    return version.predictor.preprocess(decode_frame(frame), None)


# ---- mirroring ------------------------------------------------------------------------------------------------


def test_watch_mirrors_stream_and_http_answers_with_the_models_input_as_thumbnail(tmp_path, default_dir):
    # Thumbnails at up to 20 a second, so the HTTP answer below (0.1 s after the stream's) gets one too.
    with LiveServer(make_settings(tmp_path, default_dir, watch_thumbnail_hz=20.0)) as server:

        async def main():
            async with (
                websockets.connect(server.ws + "/v1/watch?sensor=sim_tip_0") as one,
                websockets.connect(server.ws + "/v1/watch") as every,
                websockets.connect(server.ws + "/v1/watch?sensor=sim_tip_1&thumbnails=0") as other,
            ):
                hello = json.loads(await one.recv())
                assert hello == {
                    "type": "hello",
                    "sensor": "sim_tip_0",
                    "max_hz": 20.0,
                    "thumbnails": True,
                    "thumbnail_hz": 20.0,
                    "thumbnail_px": 64,
                }
                assert json.loads(await every.recv())["sensor"] is None
                assert json.loads(await other.recv())["thumbnails"] is False

                # A stream answer: the watch item carries the same numbers, trust, model and version.
                async with websockets.connect(server.ws + "/v1/stream?sensor=sim_tip_0") as s:
                    await s.send(FR[0])
                    answer = json.loads(await s.recv())
                item = await _next_item(one, "sim_tip_0")
                assert item["transport"] == "stream"
                assert (item["model"], item["version"]) == (answer["model"], answer["version"]) == ("default", "1")
                assert item["values"] == {k: answer[k] for k in ("z", "Rx", "Ry", "Fx", "Fy", "Fz")}
                assert item["trust"] == answer["trust"]
                assert item["units"] == {"z": "mm", "Rx": "deg", "Ry": "deg", "Fx": "N", "Fy": "N", "Fz": "N"}
                assert item["answered"] == 1 and item["p50_ms"] == item["p99_ms"] == item["latency_ms"] > 0
                assert item["stream_dropped"] == 0
                # The thumbnail is the model's input: the preprocessed frame (32 px here, under the 64 px bound).
                head, _, data = item["thumbnail"].partition(",")
                assert head == "data:image/png;base64"
                thumb = decode_frame(base64.b64decode(data))
                assert np.array_equal(thumb, _processed(server, FR[0]))
                every_item = await _next_item(every, "sim_tip_0")
                assert every_item["values"] == item["values"]

                # An HTTP batch: the last frame's answer stands for the request.
                await asyncio.sleep(0.1)
                r = httpx.post(server.http + "/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR[1:3])})
                assert r.status_code == 200, r.text
                body = r.json()
                item = await _next_item(one, "sim_tip_0", want=lambda i: i["transport"] == "http")
                assert item["values"] == body["predictions"][-1] and item["trust"] == body["trust"][-1]
                assert item["answered"] == 3  # 1 streamed + 2 in the batch
                thumb = decode_frame(base64.b64decode(item["thumbnail"].partition(",")[2]))
                assert np.array_equal(thumb, _processed(server, FR[2]))

                # The sim_tip_1 viewer saw none of it; it sees its own sensor, without thumbnails.
                with pytest.raises(TimeoutError):
                    await asyncio.wait_for(other.recv(), 0.5)
                r = httpx.post(server.http + "/v1/predict", json={"sensor": "sim_tip_1", "frames": b64(FR[:1])})
                item = await _next_item(other, "sim_tip_1")
                assert item["values"] == r.json()["predictions"][0] and "thumbnail" not in item
                assert (await _next_item(every, "sim_tip_1"))["values"] == item["values"]

        asyncio.run(main())
        metrics = httpx.get(server.http + "/metrics").text
        assert "tactile_watch_messages_total" in metrics and "tactile_watch_viewers 0.0" in metrics


def test_a_canary_run_is_not_shown_as_the_sensors_answer(tmp_path, default_dir):
    settings = make_settings(tmp_path, default_dir)
    with running(settings) as c:
        cand = make_checkpoint(tmp_path / "cand", seed=33)
        ModelStore(settings.store).publish(
            "default",
            cand / "model.safetensors",
            json.loads((cand / "manifest.json").read_text()),
            aliases=("staging",),
            validate=validate_checkpoint,
        )
        r = c.put("/v1/sensors/sim_tip_0/canary", json={"model": "default:staging", "share": 1.0}, headers=AUTH)
        assert r.status_code == 200, r.text
        wait_for(lambda: c.get("/v1/sensors/sim_tip_0/canary").json()["loaded"], what="candidate loaded")
        hub = c.app.state.watch
        seen = []
        publish = hub.publish
        hub.publish = lambda result, *a: (seen.append((result.model, result.version)), publish(result, *a))
        with c.websocket_connect("/v1/watch?sensor=sim_tip_0&thumbnails=0") as ws:
            assert ws.receive_json()["type"] == "hello"
            (viewer,) = hub.viewers
            for _ in range(3):
                assert c.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR[:1])}).status_code == 200
            wait_for(lambda: c.get("/v1/sensors/sim_tip_0/canary").json()["frames_compared"] == 3, what="compared")
            versions = set()
            while True:  # every message sent for those answers
                versions |= {(i["model"], i["version"]) for i in ws.receive_json()["items"]}
                if not viewer.dirty:
                    break
        assert ("default", "2") in seen  # the candidate's runs reached the hub ...
        assert versions == {("default", "1")}  # ... and were not shown as answers


# ---- rate bounds and slow viewers -----------------------------------------------------------------------------


def test_watch_sends_at_most_its_rates(tmp_path, default_dir, hand):
    settings = make_settings(tmp_path, default_dir, watch_max_hz=10.0, watch_thumbnail_hz=2.0)
    tips = hand("sim_tip_0", "sim_tip_1")
    with LiveServer(settings) as server:

        async def main():
            async with websockets.connect(server.ws + "/v1/watch") as viewer:
                assert json.loads(await viewer.recv())["max_hz"] == 10.0
                got = []

                async def read():
                    while True:
                        got.append((time.monotonic(), json.loads(await viewer.recv())))

                reader = asyncio.create_task(read())
                result = await stream(server.http, tips, rate=60.0, seconds=3.0, mode="hand", live=False)
                await asyncio.sleep(0.3)
                reader.cancel()
                return result, got

        result, got = asyncio.run(main())
        answered = result["total"]["answered"]
        span = got[-1][0] - got[0][0]
        items = [i for _, m in got for i in m["items"]]
        thumbs = {s: sum("thumbnail" in i for i in items if i["sensor"] == s) for s in ("sim_tip_0", "sim_tip_1")}
        per_sensor = {s: sum(i["sensor"] == s for i in items) for s in ("sim_tip_0", "sim_tip_1")}
        # Both sensors' answers come in one message a tick: at most 10 messages a second (one early, at once).
        assert answered > 3 * len(got), (result["total"], len(got))  # answers came faster than the bound
        assert 3 * span <= len(got) <= 10 * span + 2, (len(got), span)
        assert all(n <= 10 * span + 2 for n in per_sensor.values()), per_sensor
        assert all(1 <= n <= 2 * span + 2 for n in thumbs.values()), (thumbs, span)
        # Every answer was either sent or, held back by the rate, replaced by a newer one and counted.
        assert got[-1][1]["viewer_dropped"] + len(items) == answered and len(items) < answered / 2
        assert server.app.state.watch.thumbnails_made <= 2 * 2 * (span + 1)


def test_a_stalled_viewer_does_not_slow_a_60hz_stream(tmp_path, default_dir, hand):
    # Frequent thumbnails make each viewer's traffic large, so a stalled one backs up within a second.
    settings = make_settings(tmp_path, default_dir, watch_max_hz=50.0, watch_thumbnail_hz=30.0)
    server = LiveServer(settings)
    # A slow link: accepted sockets inherit the listener's small, fixed kernel send buffer (no autotuning to MBs),
    # so what the stalled viewer does not read backs up into the server's own buffer within a second or two.
    server.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 8192)
    with server:
        hub = server.app.state.watch

        async def main():
            # A reading viewer watches throughout. Runs without (A) and with (B) a stalled viewer alternate, three
            # of each, so the load of a shared box falls on both alike.
            async with websockets.connect(server.ws + "/v1/watch") as viewer:
                await viewer.recv()
                received = []

                async def read():
                    while True:
                        await viewer.recv()
                        received.append(time.monotonic())

                reader = asyncio.create_task(read())

                async def run() -> dict:
                    n = len(received)
                    result = await stream(server.http, hand("sim_tip_0"), 60.0, 1.5, "sockets", live=False)
                    return {**result["total"], "viewer_messages": len(received) - n}

                a_runs, b_runs = [], []
                for _ in range(3):
                    a_runs.append(await run())
                    stalled = await asyncio.to_thread(stalled_watch_socket, "127.0.0.1", server.port)
                    try:
                        await asyncio.to_thread(wait_for, lambda: len(hub.viewers) == 2, what="the stalled viewer")
                        (slow,) = (v for v in hub.viewers if v.sent < 3)
                        await run()  # answers to fill the stalled viewer's socket
                        sent, dropped = slow.sent, slow.dropped
                        b = await run()
                        b_runs.append({**b, "slow_sent": slow.sent - sent, "slow_dropped": slow.dropped - dropped})
                    finally:
                        stalled.close()
                    await asyncio.to_thread(wait_for, lambda: len(hub.viewers) == 1, what="the stalled viewer gone")
                reader.cancel()
                return a_runs, b_runs

        a_runs, b_runs = asyncio.run(main())
    for run in a_runs + b_runs:
        assert run["lost"] == 0 and run["errors"] == 0, run
        assert run["viewer_messages"] >= 10, run  # the reading viewer got its messages all along
    for b in b_runs:
        # The stalled viewer took no more messages (its socket is full) while answers kept coming: they were
        # dropped for it, not waited on.
        assert b["slow_sent"] <= 1 and b["slow_dropped"] >= b["answered"] - 2, b
    # The stream kept its pace with the stalled viewer: as many answers, median latency within noise of the A runs.
    assert sum(b["answered"] for b in b_runs) >= 0.8 * sum(a["answered"] for a in a_runs), (a_runs, b_runs)
    p50_a = float(np.median([a["p50_ms"] for a in a_runs]))
    p50_b = float(np.median([b["p50_ms"] for b in b_runs]))
    assert p50_b <= 2.0 * p50_a + 10.0, (p50_a, p50_b, a_runs, b_runs)


# ---- refusals and keys ------------------------------------------------------------------------------------------


def _refusal(ws) -> tuple[dict, int, str]:
    message = ws.receive_json()
    with pytest.raises(WebSocketDisconnect) as closed:
        ws.receive_json()
    return message, closed.value.code, closed.value.reason


def test_unknown_sensor_is_refused_with_a_reason(tmp_path, default_dir):
    with running(make_settings(tmp_path, default_dir)) as c:
        with c.websocket_connect("/v1/watch?sensor=no_such_tip") as ws:
            message, code, reason = _refusal(ws)
        assert message == {
            "type": "error",
            "code": "unknown_sensor",
            "error": "unknown sensor 'no_such_tip'; see GET /v1/sensors",
        }
        assert code == 1008 and reason == message["error"]
        with c.websocket_connect("/v1/watch?sensor=sim_tip_2") as ws:  # a known one is watched
            assert ws.receive_json()["sensor"] == "sim_tip_2"


def test_viewers_beyond_the_limit_are_refused(tmp_path, default_dir):
    with running(make_settings(tmp_path, default_dir, watch_max_viewers=1)) as c:
        with c.websocket_connect("/v1/watch") as first:
            assert first.receive_json()["type"] == "hello"
            with c.websocket_connect("/v1/watch") as second:
                message, code, _ = _refusal(second)
        assert message["code"] == "too_many_viewers" and code == 1013


def test_no_key_needed_by_default(tmp_path, default_dir):
    with running(make_settings(tmp_path, default_dir)) as c:
        assert c.get("/ui/config").json()["require_key"] is False
        assert c.get("/ui/calibrations").status_code == 200
        with c.websocket_connect("/v1/watch") as ws:
            assert ws.receive_json()["type"] == "hello"


def test_the_key_is_required_when_ui_require_key_is_set(tmp_path, default_dir):
    with running(make_settings(tmp_path, default_dir, ui_require_key=True)) as c:
        assert c.get("/ui/config").json()["require_key"] is True
        assert c.get("/ui").status_code == 200  # the page itself holds no data; it asks for the key
        assert c.get("/ui/calibrations").status_code == 401
        assert c.get("/ui/calibrations", headers={"X-API-Key": "wrong"}).status_code == 403
        assert c.get("/ui/calibrations", headers={"X-API-Key": KEY}).status_code == 200
        # Headers (a script), or a first message (a browser, which cannot set headers on a WebSocket).
        with c.websocket_connect("/v1/watch", headers=AUTH) as ws:
            assert ws.receive_json()["type"] == "hello"
        with c.websocket_connect("/v1/watch") as ws:
            ws.send_text(json.dumps({"api_key": KEY}))
            assert ws.receive_json()["type"] == "hello"
        with c.websocket_connect("/v1/watch") as ws:
            ws.send_text(json.dumps({"hello": "no key"}))
            message, code, reason = _refusal(ws)
            assert message["code"] == "unauthorized" and code == 1008 and "API key is required" in reason
        with c.websocket_connect("/v1/watch", headers={"X-API-Key": "wrong"}) as ws:
            message, code, _ = _refusal(ws)
            assert message["code"] == "forbidden" and code == 1008
        with c.websocket_connect("/v1/watch?sensor=no_such_tip") as ws:  # no key: not even told it is unknown
            ws.send_text("not json")
            assert _refusal(ws)[0]["code"] == "unauthorized"
        assert not c.app.state.watch.viewers


def test_ui_require_key_without_a_configured_key_refuses_everyone(tmp_path, default_dir):
    with running(make_settings(tmp_path, default_dir, ui_require_key=True, api_key=None)) as c:
        with c.websocket_connect("/v1/watch", headers=AUTH) as ws:
            assert _refusal(ws)[0]["code"] == "no_api_key_configured"
        assert c.get("/ui/calibrations", headers=AUTH).status_code == 403


def test_the_host_and_origin_guard_covers_the_watch_socket(tmp_path, default_dir):
    with LiveServer(make_settings(tmp_path, default_dir)) as server:

        async def main():
            async with websockets.connect(server.ws + "/v1/watch", origin=server.http) as ws:
                assert json.loads(await ws.recv())["type"] == "hello"  # the page's own origin
            with pytest.raises(websockets.InvalidStatus) as refused:
                async with websockets.connect(server.ws + "/v1/watch", origin="http://evil.example"):
                    pass
            assert refused.value.response.status_code == 403

        asyncio.run(main())


# ---- nobody watching --------------------------------------------------------------------------------------------


def test_nobody_watching_costs_no_publish_and_no_thumbnail(tmp_path, default_dir):
    with running(make_settings(tmp_path, default_dir)) as c:
        hub = c.app.state.watch
        calls = []
        publish = hub.publish
        hub.publish = lambda *a: (calls.append(a[0].sensor), publish(*a))

        def predict():
            assert c.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR[:2])}).status_code == 200

        predict()
        with c.websocket_connect("/v1/stream?sensor=sim_tip_1") as s:
            s.send_bytes(FR[0])
            assert "z" in s.receive_json()
        assert calls == [] and hub.sensors == {}
        with c.websocket_connect("/v1/watch?thumbnails=0") as ws:
            assert ws.receive_json()["type"] == "hello"
            predict()
            assert ws.receive_json()["items"][0]["sensor"] == "sim_tip_0"
        assert calls == ["sim_tip_0"] and hub.thumbnails_made == 0  # no viewer asked for thumbnails
        wait_for(lambda: not hub.viewers, what="the viewer gone")
        assert hub.sensors == {}  # the last viewer's going let go of the frames
        predict()
        assert calls == ["sim_tip_0"]


# ---- the page ---------------------------------------------------------------------------------------------------


def test_the_page_and_its_files(tmp_path, default_dir):
    with running(make_settings(tmp_path, default_dir)) as c:
        r = c.get("/ui")
        assert r.status_code == 200 and r.headers["content-type"] == "text/html; charset=utf-8"
        assert "script-src 'self'" in r.headers["content-security-policy"]
        scripts = re.findall(r'(?:src|href)="(/ui/static/[^"]+)"', r.text)
        assert set(scripts) == {
            "/ui/static/uPlot.min.css",
            "/ui/static/app.css",
            "/ui/static/uPlot.iife.min.js",
            "/ui/static/app.js",
        }
        for path in scripts:
            f = c.get(path)
            assert f.status_code == 200 and f.content == (UI / "static" / path.rsplit("/", 1)[1]).read_bytes()
        assert c.get("/ui/static/app.js").headers["content-type"].startswith("text/javascript")
        for bad in ("nope.js", "..%2Fwatch.py", "VENDORED.md"):
            assert c.get(f"/ui/static/{bad}").status_code == 404
        assert set(FILES) == {p.name for p in (UI / "static").iterdir()}


def test_the_vendored_files_are_the_ones_recorded():
    listed = dict(
        (name, digest)
        for digest, name in re.findall(r"^([0-9a-f]{64})  (\S+)$", (UI / "VENDORED.md").read_text(), re.M)
    )
    assert set(listed) == {"uPlot.iife.min.js", "uPlot.min.css", "uPlot.LICENSE.txt"}
    for name, digest in listed.items():
        assert hashlib.sha256((UI / "static" / name).read_bytes()).hexdigest() == digest, name


# ---- the hub alone ------------------------------------------------------------------------------------------------


def test_hub_statistics_and_slots():
    from service.domain import Priority
    from service.served import InferenceResult
    from service.settings import Settings
    from service.watch import WINDOW, Viewer, WatchHub

    hub = WatchHub(Settings(watch_thumbnail_hz=0.0))
    viewer = Viewer(None, thumbnails=True)
    hub.add(viewer)
    rng = np.random.default_rng(3)
    latencies = rng.uniform(1, 50, 300)
    frame = np.zeros((1, 8, 8), np.uint8)
    for i, ms in enumerate(latencies):
        values = {"z": float(i)}
        result = InferenceResult("m", "1", "s", ("z",), {"z": "mm"}, np.zeros((1, 1)), [values], float(ms), [{}])
        hub.publish(result, frame, Priority.BATCH)
    (item,) = hub.take(viewer)["items"]
    # The newest answer; the percentiles over the last WINDOW latencies, as numpy computes them.
    assert item["values"] == {"z": 299.0} and item["transport"] == "http" and item["answered"] == 300
    window = latencies[-WINDOW:]
    assert item["p50_ms"] == round(float(np.percentile(window, 50)), 3)
    assert item["p99_ms"] == round(float(np.percentile(window, 99)), 3)
    assert "thumbnail" not in item  # TACTILE_WATCH_THUMBNAIL_HZ=0: none
    assert viewer.dropped == 299 and hub.take(viewer) is None  # one slot per sensor: 299 replaced, nothing new
    hub.remove(viewer)
    assert hub.sensors == {} and not hub.viewers
