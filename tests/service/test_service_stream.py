"""WebSocket streaming against a real uvicorn on 127.0.0.1: answer order, drop-oldest under overload, the hand
multiplexing framing, per-frame errors that do not kill the socket, oversized messages, and the tactile-serve CLI."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from support import KEY, LiveServer, b64, frames, make_settings, wait_for
from tactile.predictor import Predictor

FR = frames(6, seed=9)


# The settings must come from the test, not from the shell that runs it.
pytestmark = pytest.mark.usefixtures("no_tactile_env")


def hand_message(sensor: str, frame: bytes) -> bytes:
    sid = sensor.encode()
    return bytes([len(sid)]) + sid + frame


def dropped_so_far(server: LiveServer, sensor: str) -> float:
    text = httpx.get(server.http + "/metrics").text
    m = re.search(rf'^tactile_dropped_frames_total{{sensor="{sensor}"}} (\S+)$', text, re.M)
    return float(m.group(1)) if m else 0.0


def test_stream_answers_in_order_and_drops_oldest_when_outpaced(tmp_path, default_dir, monkeypatch):
    gate = threading.Event()
    gate.set()
    original = Predictor.serve_processed

    def gated(self, images):  # a model that stalls while the gate is closed: the client outpaces it
        gate.wait(30)
        return original(self, images)

    monkeypatch.setattr(Predictor, "serve_processed", gated)
    sent = 50
    with LiveServer(make_settings(tmp_path, default_dir, ws_pending_frames=2)) as server:
        with connect(server.ws + "/v1/stream?sensor=sim_tip_0", open_timeout=10) as ws:
            gate.clear()
            for i in range(sent):
                ws.send(FR[i % len(FR)])
            # One frame is inside the stalled model, two wait in the socket's buffer, the rest were dropped oldest-first.
            wait_for(lambda: dropped_so_far(server, "sim_tip_0") == sent - 3, what="47 frames dropped")
            gate.set()
            answers = [json.loads(ws.recv(timeout=10)) for _ in range(3)]
            seqs = [a["seq"] for a in answers]
            assert seqs == sorted(seqs) and seqs[-2:] == [sent - 2, sent - 1]  # the newest frames survive
            assert answers[-1]["dropped"] == sent - 3
            assert len(answers) + answers[-1]["dropped"] == sent  # answered + dropped = sent: nothing lost silently
            assert all(a["sensor"] == "sim_tip_0" and "Fz" in a and a["latency_ms"] > 0 for a in answers)
            # At a pace the model keeps up with, nothing more is dropped and seq keeps counting.
            for i in range(5):
                ws.send(FR[i])
                a = json.loads(ws.recv(timeout=10))
                assert a["seq"] == sent + i and a["dropped"] == sent - 3


def test_stream_hand_multiplexing_and_per_frame_errors(tmp_path, default_dir):
    settings = make_settings(tmp_path, default_dir, ws_pending_frames=64, ws_max_message_bytes=20_000)
    tips = ["sim_tip_0", "sim_tip_1", "sim_tip_2"]
    with LiveServer(settings) as server:
        with connect(server.ws + "/v1/stream", open_timeout=10, max_size=None) as ws:
            for i in range(3):
                for tip in tips:
                    ws.send(hand_message(tip, FR[i]))
            answers = [json.loads(ws.recv(timeout=10)) for _ in range(9)]
            for tip in tips:
                mine = [a for a in answers if a["sensor"] == tip]
                assert [a["seq"] for a in mine] == [0, 1, 2] and all(a["dropped"] == 0 for a in mine)
            # Same frame, same model: every fingertip on the default model gets the same numbers.
            firsts = [next(a for a in answers if a["sensor"] == t and a["seq"] == 0) for t in tips]
            assert firsts[0]["Fz"] == firsts[1]["Fz"] == firsts[2]["Fz"]

            ws.send(hand_message("ghost_tip", FR[0]))
            err = json.loads(ws.recv(timeout=10))
            assert err["sensor"] == "ghost_tip" and err["code"] == "not_found"
            ws.send(b"\x00abc")
            assert json.loads(ws.recv(timeout=10))["code"] == "bad_framing"
            ws.send(b"\x09short")
            assert json.loads(ws.recv(timeout=10))["code"] == "bad_framing"
            ws.send("a text message")
            assert json.loads(ws.recv(timeout=10))["code"] == "text_message"
            ws.send(hand_message("sim_tip_1", b"\x89PNG\r\n\x1a\n garbage"))
            err = json.loads(ws.recv(timeout=10))
            assert err["seq"] == 3 and err["sensor"] == "sim_tip_1" and err["code"] == "bad_frame"
            ws.send(hand_message("sim_tip_1", FR[0]))  # the socket lives on
            assert json.loads(ws.recv(timeout=10))["seq"] == 4

            ws.send(hand_message("sim_tip_0", b"\x89PNG" + b"\x00" * 30_000))
            err = json.loads(ws.recv(timeout=10))
            assert err["code"] == "message_too_big" and "20000" in err["error"]
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
            assert closed.value.rcvd.code == 1009
        # The service itself is unharmed.
        assert httpx.get(server.http + "/v2/health/ready").status_code == 200


def test_stream_unknown_sensor_is_refused_with_a_message(tmp_path, default_dir):
    with LiveServer(make_settings(tmp_path, default_dir)) as server:
        with connect(server.ws + "/v1/stream?sensor=ghost", open_timeout=10) as ws:
            err = json.loads(ws.recv(timeout=10))
            assert err["code"] == "not_found" and "ghost" in err["error"]
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
            assert closed.value.rcvd.code == 1008


def test_stream_and_http_agree_over_the_network(tmp_path, default_dir):
    with LiveServer(make_settings(tmp_path, default_dir)) as server:
        with connect(server.ws + "/v1/stream?sensor=sim_tip_2", open_timeout=10) as ws:
            for i, frame in enumerate(FR[:3]):
                ws.send(frame)
                streamed = json.loads(ws.recv(timeout=10))
                r = httpx.post(server.http + "/v1/predict", json={"sensor": "sim_tip_2", "frames": b64([frame])})
                http = r.json()["predictions"][0]
                assert streamed["seq"] == i
                assert {t: streamed[t] for t in http} == http


def _spawn_cli(port: int, store, default_dir):
    env = {
        **os.environ,
        "TACTILE_DEFAULT_MODEL_DIR": str(default_dir),
        "TACTILE_SHIPPED_MODELS": "{}",
        "TACTILE_API_KEY": KEY,
        "TACTILE_RELOAD_POLL_S": "0.1",
    }
    cmd = [
        sys.executable,
        "-c",
        "from service.cli import main; main()",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--store",
        str(store),
    ]
    return subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)


def _wait_cli_ready(port: int, proc) -> None:
    def ready():
        assert proc.poll() is None, proc.stderr.read()[-3000:]
        try:
            return httpx.get(f"http://127.0.0.1:{port}/v2/health/ready", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    wait_for(ready, 60, interval=0.1, what="tactile-serve ready")


def test_tactile_serve_cli_on_an_empty_store_and_restart_after_kill9(tmp_path, default_dir):
    import signal
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    base = f"http://127.0.0.1:{port}"
    store = tmp_path / "s"
    t0 = time.perf_counter()
    proc = _spawn_cli(port, store, default_dir)
    try:
        _wait_cli_ready(port, proc)
        assert time.perf_counter() - t0 < 60
        assert [s["id"] for s in httpx.get(base + "/v1/sensors").json()] == ["sim_tip_0", "sim_tip_1", "sim_tip_2"]
        # Publish a second version through the API and make it production, then kill -9 mid-stream.
        files = {
            "file": ("model.safetensors", (default_dir / "model.safetensors").read_bytes()),
            "manifest": ("manifest.json", (default_dir / "manifest.json").read_bytes()),
        }
        assert (
            httpx.post(base + "/v1/models/default/versions", files=files, headers={"X-API-Key": KEY}).status_code == 201
        )
        r = httpx.put(base + "/v1/models/default/aliases/production", json={"version": "2"}, headers={"X-API-Key": KEY})
        assert r.status_code == 200
        wait_for(lambda: httpx.get(base + "/v1/sensors/sim_tip_0").json()["version"] == "2", what="sensor on v2")
        before = {s["id"]: s["version"] for s in httpx.get(base + "/v1/sensors").json()}
        with connect(f"ws://127.0.0.1:{port}/v1/stream?sensor=sim_tip_0", open_timeout=10) as ws:
            ws.send(FR[0])
            assert json.loads(ws.recv(timeout=10))["version"] == "2"
            for f in FR:
                ws.send(f)
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.terminate()
        _, err = proc.communicate(timeout=20)
    lines = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
    assert any(line["msg"] == "serving table ready" for line in lines), err[-2000:]
    assert all({"ts", "level", "logger", "msg"} <= set(line) for line in lines)
    assert KEY not in err

    proc = _spawn_cli(port, store, default_dir)  # same store, after the crash
    try:
        _wait_cli_ready(port, proc)
        assert {s["id"]: s["version"] for s in httpx.get(base + "/v1/sensors").json()} == before
        model = httpx.get(base + "/v1/models/default").json()
        assert model["versions"] == ["1", "2"] and model["aliases"] == {"latest": "2", "production": "2"}
        assert (
            httpx.post(base + "/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR[:1])}).json()["version"]
            == "2"
        )
    finally:
        proc.terminate()
        proc.communicate(timeout=20)


def test_a_client_that_never_reads_does_not_stall_the_others(tmp_path, default_dir):
    with LiveServer(make_settings(tmp_path, default_dir, ws_send_buffer=8)) as server:
        with connect(server.ws + "/v1/stream?sensor=sim_tip_1", open_timeout=10, close_timeout=1) as hog:
            for i in range(1500):  # and never reads an answer
                hog.send(FR[i % len(FR)])
            wait_for(lambda: dropped_so_far(server, "sim_tip_1") > 0, what="the hog's frames being dropped")
            with connect(server.ws + "/v1/stream?sensor=sim_tip_0", open_timeout=10) as ws:
                for i in range(20):
                    t = time.perf_counter()
                    ws.send(FR[i % len(FR)])
                    answer = json.loads(ws.recv(timeout=5))
                    assert answer["seq"] == i and answer["dropped"] == 0
                    assert time.perf_counter() - t < 2.0

        def sockets_open():
            text = httpx.get(server.http + "/metrics").text
            return float(re.search(r"^tactile_ws_connections (\S+)$", text, re.M).group(1))

        wait_for(lambda: sockets_open() == 0, what="both sockets cleaned up")


def test_a_flooding_sensor_is_slowed_at_the_source_and_nothing_is_lost(tmp_path, default_dir):
    """Over ``ws_max_fps_per_sensor`` the service stops reading the socket for a moment (TCP back-pressure) instead
    of reading and dropping: the flood takes as long as the limit says, and answered + dropped still equals sent."""
    sent, rate = 60, 40.0
    burst = rate / 4
    with LiveServer(make_settings(tmp_path, default_dir, ws_max_fps_per_sensor=rate)) as server:
        with connect(server.ws + "/v1/stream?sensor=sim_tip_0", open_timeout=10) as ws:
            t0 = time.monotonic()
            for i in range(sent):
                ws.send(FR[i % len(FR)])
            answered, dropped = 0, 0
            while answered + dropped < sent:
                a = json.loads(ws.recv(timeout=20))
                assert "error" not in a, a
                answered += 1
                dropped = a["dropped"]
            elapsed = time.monotonic() - t0
        text = httpx.get(server.http + "/metrics").text
    assert answered + dropped == sent
    assert elapsed >= 0.9 * (sent - burst) / rate, f"{sent} frames were taken in {elapsed:.2f} s, faster than {rate}/s"
    paced = re.search(r'^tactile_stream_paced_total\{sensor="sim_tip_0"\} (\S+)$', text, re.M)
    assert paced and float(paced.group(1)) > 0
