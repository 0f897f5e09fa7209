"""The service's edge: connection and body timeouts, connection and resource limits, what a public read shows, the
Host/Origin allowlist, sensor list pages, route-labelled metrics and the errors a client meets first.

Each test fails on the code before these limits existed (b1a9b58) and passes with them; the
subprocess tests run a real ``tactile-serve`` (the same uvicorn protocol and middleware as production).
"""

from __future__ import annotations

import base64
import json
import logging
import os
import resource
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from starlette.websockets import WebSocketDisconnect

from support import (
    AUTH,
    KEY,
    LiveServer,
    b64,
    build_default_model,
    frames,
    make_settings,
    running,
    wait_for,
)

pytestmark = pytest.mark.usefixtures("no_tactile_env")

FR = frames(2, seed=3)


@pytest.fixture
def client(tmp_path, default_dir):
    with running(make_settings(tmp_path, default_dir)) as c:
        yield c


# ------------------------------------------------------------------------------------------------ a real server


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Serve:
    """``tactile-serve`` in a subprocess on 127.0.0.1 with the given TACTILE_* settings (and an fd limit)."""

    def __init__(self, tmp: Path, default_dir: Path, nofile: int | None = None, **env):
        self.port = _free_port()
        self.log = tmp / "serve.log"
        e = {k: v for k, v in os.environ.items() if not k.startswith("TACTILE_")}
        e.update(
            TACTILE_DEFAULT_MODEL_DIR=str(default_dir),
            TACTILE_SHIPPED_MODELS="{}",
            TACTILE_API_KEY=KEY,
            TACTILE_LOG_LEVEL="WARNING",
            TACTILE_RELOAD_POLL_S="0.2",
        )
        e.update({f"TACTILE_{k.upper()}": str(v) for k, v in env.items()})
        exe = Path(sys.executable).with_name("tactile-serve")
        cmd = [str(exe), "--host", "127.0.0.1", "--port", str(self.port), "--store", str(tmp / "store")]

        def limit():
            if nofile is not None:
                resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))

        self.proc = subprocess.Popen(
            cmd, env=e, stdout=subprocess.DEVNULL, stderr=self.log.open("ab"), preexec_fn=limit
        )
        self.http = f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> Serve:
        def ready():
            if self.proc.poll() is not None:
                raise RuntimeError(self.log.read_text()[-2000:])
            try:
                return httpx.get(self.http + "/v2/health/ready", timeout=2).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(ready, 60, interval=0.1, what="tactile-serve ready")
        return self

    def __exit__(self, *exc) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


def _predict(base: str, timeout: float = 5.0) -> httpx.Response:
    return httpx.post(base + "/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR[:1])}, timeout=timeout)


SLOW_HEAD = (
    b"POST /v1/predict HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\n"
    b"Content-Length: 1000000\r\n\r\n{"
)


def _slow_body_sockets(port: int, n: int) -> list[socket.socket]:
    """``n`` connections from 127.0.0.3 and .4 that send a predict's head claiming a 1 MB body, one byte of it, then
    nothing (two addresses: each holds at most its per-client share of the admission slots)."""
    socks = []
    for i in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=10, source_address=(f"127.0.0.{3 + i % 2}", 0))
        s.sendall(SLOW_HEAD)
        socks.append(s)
    return socks


def _answer(s: socket.socket, timeout: float) -> bytes:
    s.settimeout(timeout)
    got = b""
    try:
        while True:
            more = s.recv(65536)
            if not more:
                break
            got += more
    except (TimeoutError, OSError):
        pass
    return got


def test_slow_bodies_are_cut_off_and_free_their_admission_slots(tmp_path, default_dir):
    # 70 slowloris bodies against 64 admission slots. Before body timeouts existed they held every slot for as
    # long as they stayed open (every predict 503 overloaded); now each is answered 408 within body_timeout_s.
    with Serve(tmp_path, default_dir, body_timeout_s=1.5) as srv:
        socks = _slow_body_sockets(srv.port, 70)
        try:
            wait_for(lambda: _predict(srv.http).status_code == 503, 5, interval=0.05, what="the slots to be held")
            t0 = time.monotonic()
            wait_for(lambda: _predict(srv.http).status_code == 200, 6, interval=0.1, what="a predict to be served")
            freed_s = time.monotonic() - t0
            answers = [_answer(s, 3) for s in socks[:8]]
        finally:
            for s in socks:
                s.close()
    assert freed_s < 4, freed_s
    assert all(a.startswith(b"HTTP/1.1 408") and b"body_timeout" in a for a in answers), answers[:2]


def test_one_client_holding_its_bodies_back_leaves_slots_to_the_others(tmp_path, default_dir):
    # 8 slots, 4 per client: 8 slow bodies from 127.0.0.2 hold 4 (the rest are shed at the door), and a predict
    # from 127.0.0.1 is served at once, long before the body timeout frees them. Before, they held all 8.
    settings = make_settings(tmp_path, default_dir, max_inflight_requests=8, max_inflight_requests_per_client=4)
    with LiveServer(settings) as srv:
        socks = []
        try:
            for _ in range(8):
                s = socket.create_connection(("127.0.0.1", srv.port), timeout=10, source_address=("127.0.0.2", 0))
                s.sendall(SLOW_HEAD)
                socks.append(s)
            time.sleep(0.5)
            r = _predict(srv.http)
            shed = [_answer(s, 0.5) for s in socks]
        finally:
            for s in socks:
                s.close()
    assert r.status_code == 200, r.text
    assert sum(a.startswith(b"HTTP/1.1 503") and b"per-client limit" in a for a in shed) == 4


def test_a_trickled_body_below_the_minimum_rate_is_cut_off(tmp_path, default_dir):
    # One byte every 0.3 s never leaves a gap of body_timeout_s, but averages 3 bytes/s: cut off by the rate.
    settings = make_settings(tmp_path, default_dir, body_timeout_s=1.0, body_min_rate_bytes_s=1000.0)
    with LiveServer(settings) as srv:
        with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as s:
            s.sendall(
                b"POST /v1/predict HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\n"
                b"Content-Length: 100000\r\n\r\n"
            )
            t0 = time.monotonic()
            s.settimeout(0.3)
            got = b""
            while time.monotonic() - t0 < 8 and not got:
                try:
                    s.sendall(b" ")
                    got = s.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    break
    assert got.startswith(b"HTTP/1.1 408"), got[:200]
    assert time.monotonic() - t0 < 4


def test_a_request_head_that_never_completes_gets_408_and_is_closed(tmp_path, default_dir):
    settings = make_settings(tmp_path, default_dir, header_timeout_s=0.5)
    with LiveServer(settings) as srv:
        with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as s:
            s.sendall(b"POST /v1/predict HTTP/1.1\r\nHost: loc")
            t0 = time.monotonic()
            got = _answer(s, 5)
        with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as idle:  # opened, nothing sent
            idle_got = _answer(idle, 5)
        # A complete request is not affected.
        assert httpx.get(srv.http + "/v2/health/live").status_code == 200
    assert got.startswith(b"HTTP/1.1 408") and b"header_timeout" in got, got[:200]
    assert time.monotonic() - t0 < 4
    assert idle_got.startswith(b"HTTP/1.1 408"), idle_got[:200]


def test_connections_beyond_the_fd_derived_cap_are_refused_cleanly_and_the_store_keeps_working(tmp_path, default_dir):
    # RLIMIT_NOFILE 256 and the default reserve of 128: at most 128 connections. Before the cap, connections were
    # accepted until accept() and the store's own opens failed with EMFILE.
    with Serve(tmp_path, default_dir, nofile=256) as srv:
        keep = httpx.Client(base_url=srv.http, timeout=10)  # an operator's connection, opened before the flood
        assert keep.get("/v1/models").status_code == 200
        socks, refused = [], 0
        try:
            for _ in range(200):
                s = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
                socks.append(s)
            for s in socks[-40:]:
                a = _answer(s, 2)
                refused += a.startswith(b"HTTP/1.1 503") and b"too_many_connections" in a
            # Store reads and writes (and the hot reload they start) on the open connection still work.
            assert keep.get("/v1/models/default").status_code == 200
            r = keep.put("/v1/models/default/aliases/canary", json={"version": "1"}, headers=AUTH)
            assert r.status_code == 200, r.text
            wait_for(lambda: keep.get("/v1/models/default").json()["aliases"].get("canary") == "1", 10, what="alias")
        finally:
            for s in socks:
                s.close()
            keep.close()
        assert refused == 40, refused
        wait_for(lambda: _predict(srv.http).status_code == 200, 10, what="service after the flood")
        assert b"Too many open files" not in srv.log.read_bytes()


def test_inference_bodies_beyond_the_in_flight_budget_get_503_before_their_body_is_read(tmp_path, default_dir):
    settings = make_settings(tmp_path, default_dir, max_inflight_body_bytes=1024 * 1024)
    with LiveServer(settings) as srv:
        # One request holds 800 kB of the 1 MiB budget while its body arrives.
        with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as s:
            s.sendall(
                b"POST /v1/predict HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\n"
                b"Content-Length: 800000\r\n\r\n{"
            )
            time.sleep(0.3)
            big = json.dumps({"sensor": "sim_tip_0", "frames": b64(FR[:1]), "pad": "x" * 400_000})
            t0 = time.perf_counter()
            r = httpx.post(
                srv.http + "/v1/predict", content=big, headers={"content-type": "application/json"}, timeout=10
            )
            refused_s = time.perf_counter() - t0
            small = _predict(srv.http)
        after = httpx.post(
            srv.http + "/v1/predict", content=big, headers={"content-type": "application/json"}, timeout=10
        )
    assert r.status_code == 503 and r.json()["code"] == "overloaded" and r.headers["retry-after"] == "1", r.text
    assert "TACTILE_MAX_INFLIGHT_BODY_BYTES" in r.json()["error"] and refused_s < 2
    assert small.status_code == 200  # a small request still fits beside the held one
    assert after.status_code == 422  # budget returned: the padded body is read (and refused for its extra field)


def test_frame_and_request_pixel_budgets_are_checked_from_the_header_before_decoding(tmp_path, default_dir):
    big = cv2.imencode(".png", np.zeros((2100, 2100), np.uint8))[1].tobytes()  # 4.4 MP > the 4 MP default
    mid = cv2.imencode(".png", np.zeros((1500, 1500), np.uint8))[1].tobytes()  # 2.25 MP
    with running(make_settings(tmp_path, default_dir, max_request_pixels=4_000_000)) as c:
        t0 = time.perf_counter()
        r = c.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64([FR[0], big])})
        assert r.status_code == 422 and r.json()["code"] == "bad_frame", r.text
        assert r.json()["error"].startswith("frame 1:") and "TACTILE_MAX_FRAME_PIXELS" in r.json()["error"]
        r = c.post(
            "/v2/models/default/infer",
            json={"inputs": [{"name": "frames", "shape": [2], "datatype": "BYTES", "data": b64([mid, mid])}]},
        )
        assert r.status_code == 413 and "TACTILE_MAX_REQUEST_PIXELS" in r.json()["error"], r.text
        assert time.perf_counter() - t0 < 2
        assert c.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64([mid])}).status_code == 200


# ------------------------------------------------------------------------------------------------ streams


def test_stream_sockets_beyond_the_per_client_and_total_limits_are_closed_with_1013(tmp_path, default_dir):
    with running(make_settings(tmp_path, default_dir, ws_max_connections_per_client=2, ws_max_connections=3)) as c:
        with (
            c.websocket_connect("/v1/stream?sensor=sim_tip_0") as a,
            c.websocket_connect("/v1/stream?sensor=sim_tip_1") as b,
        ):
            with c.websocket_connect("/v1/stream?sensor=sim_tip_2") as extra:
                with pytest.raises(WebSocketDisconnect) as e:
                    extra.receive_text()
            assert e.value.code == 1013 and "per-client limit" in e.value.reason
            a.send_bytes(FR[0])  # the two admitted sockets stream on
            assert "Fz" in json.loads(a.receive_text())
            b.send_bytes(FR[0])
            assert "Fz" in json.loads(b.receive_text())
        assert 'tactile_refused_connections_total{limit="ws_per_client"} 1.0' in c.get("/metrics").text
        with c.websocket_connect("/v1/stream?sensor=sim_tip_0") as again:  # released when they closed
            again.send_bytes(FR[0])
            assert "Fz" in json.loads(again.receive_text())
    with running(
        make_settings(tmp_path / "total", default_dir, ws_max_connections_per_client=8, ws_max_connections=2)
    ) as c:
        with c.websocket_connect("/v1/stream?sensor=sim_tip_0"), c.websocket_connect("/v1/stream?sensor=sim_tip_1"):
            with c.websocket_connect("/v1/stream?sensor=sim_tip_2") as extra:
                with pytest.raises(WebSocketDisconnect) as e:
                    extra.receive_text()
            assert e.value.code == 1013 and "TACTILE_WS_MAX_CONNECTIONS)" in e.value.reason


# ------------------------------------------------------------------------------------------------ DNS rebinding


def test_loopback_connections_are_served_only_under_loopback_names(tmp_path, default_dir):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    with LiveServer(make_settings(tmp_path, default_dir)) as srv:
        r = httpx.get(srv.http + "/v1/models", headers={"Host": "attacker.example"})
        assert r.status_code == 421 and r.json()["code"] == "host_not_allowed", r.text
        for host in ("localhost", f"localhost:{srv.port}", f"127.0.0.1:{srv.port}", "[::1]:80"):
            assert httpx.get(srv.http + "/v1/models", headers={"Host": host}).status_code == 200, host
        with pytest.raises(InvalidStatus) as e:
            connect(srv.ws + "/v1/stream?sensor=sim_tip_0", origin="http://attacker.example", open_timeout=5)
        assert e.value.response.status_code == 403
        for origin in (None, f"http://localhost:{srv.port}", "http://127.0.0.1:3000"):
            with connect(srv.ws + "/v1/stream?sensor=sim_tip_0", origin=origin, open_timeout=5) as ws:
                ws.send(FR[0])
                assert "Fz" in json.loads(ws.recv(timeout=10))
    with LiveServer(make_settings(tmp_path / "open", default_dir, allowed_hosts=("*",))) as srv:
        assert httpx.get(srv.http + "/v1/models", headers={"Host": "tactile.lab"}).status_code == 200


# ------------------------------------------------------------------------------------------------ the API key


def test_an_api_key_with_surrounding_whitespace_is_stripped_with_a_warning(tmp_path, default_dir, monkeypatch, caplog):
    caplog.set_level(logging.WARNING)
    monkeypatch.setenv("TACTILE_API_KEY", KEY + "\n")
    settings = make_settings(tmp_path, default_dir)
    del_kw = settings.model_dump()
    del_kw.pop("api_key")
    from service.settings import Settings

    with running(Settings(**del_kw)) as c:  # the key comes from the environment, as an operator sets it
        r = c.put("/v1/models/default/aliases/canary", json={"version": "1"}, headers=AUTH)
        assert r.status_code == 200, r.text
    assert "surrounding whitespace" in caplog.text and KEY not in caplog.text


# ------------------------------------------------------------------------------------------------ exposure


@pytest.fixture(scope="module")
def trained_dir(tmp_path_factory):
    """A default model whose manifest records what a real training run does: data paths, hashes, the commit, history."""
    folder = build_default_model(tmp_path_factory.mktemp("trained_model"))
    path = folder / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["checkpoint"]["provenance"].update(
        data=[{"path": "/home/lab/data/sim_tip_0", "sensor_id": "sim_tip_0", "sha256": "ab" * 32, "frames": 10}],
        code_version="32ae73c035ecfed9914637b9e8643fe9067da55a",
    )
    manifest["checkpoint"]["training"] = {"epochs_run": 2, "history": [{"epoch": 1}, {"epoch": 2}]}
    path.write_text(json.dumps(manifest))
    return folder


def test_public_model_reads_leave_out_data_paths_commit_and_history(tmp_path, trained_dir):
    with running(make_settings(tmp_path, trained_dir)) as client:
        public = client.get("/v1/models/default").json()
        private = client.get("/v1/models/default", headers=AUTH).json()
        wrong = client.get("/v1/models/default", headers={"Authorization": "Bearer nope"}).json()
    assert private["redacted"] is False and public["redacted"] is True and wrong["redacted"] is True
    assert (
        private["provenance"]["code_version"] and private["provenance"]["data"][0]["path"] == "/home/lab/data/sim_tip_0"
    )
    assert len(private["training"]["history"]) == 2
    assert "code_version" not in public["provenance"] and "history" not in public["training"]
    assert public["provenance"]["data"] == [{"sensor_id": "sim_tip_0", "frames": 10}]
    assert public["training"] == {"epochs_run": 2, "history_epochs": 2}
    assert "/home/lab" not in json.dumps(public) and "/home/lab" not in json.dumps(wrong)


def test_error_bodies_do_not_echo_the_store_path(client, tmp_path, monkeypatch):
    # The store's messages have named files by their absolute path (a store error raised with one stands for them):
    # the routers write the store's root as <store>, so an error body never shows where the store lives.
    from model_store import ModelStore
    from model_store.errors import IntegrityError

    root = (tmp_path / "store").resolve()

    def broken(self, *a, **k):
        raise IntegrityError(f"{root}/sensors/sim_tip_0.json is not valid JSON")

    monkeypatch.setattr(ModelStore, "get_sensor", broken)
    monkeypatch.setattr(ModelStore, "versions", broken)
    for path in ("/v1/sensors/sim_tip_0", "/v1/models/default", "/v1/sensors/sim_tip_0/calibrations"):
        r = client.get(path)
        assert r.status_code == 422 and "<store>/sensors/sim_tip_0.json" in r.json()["error"], (path, r.text)
        assert str(root) not in r.text, (path, r.text[:300])


# ------------------------------------------------------------------------------------------------ sensor pages


def test_sensor_list_is_paged_with_total_and_next(client):
    r = client.get("/v1/sensors?limit=2")
    assert r.status_code == 200 and [s["id"] for s in r.json()] == ["sim_tip_0", "sim_tip_1"]
    assert r.headers["x-total-count"] == "3" and r.headers["x-next-offset"] == "2"
    assert r.headers["link"] == '</v1/sensors?limit=2&offset=2>; rel="next"'
    last = client.get("/v1/sensors?limit=2&offset=2")
    assert [s["id"] for s in last.json()] == ["sim_tip_2"] and "link" not in last.headers
    assert client.get("/v1/sensors?limit=1001").status_code == 422
    assert len(client.get("/v1/sensors").json()) == 3  # default page


# ------------------------------------------------------------------------------------------------ metrics


def test_request_metrics_are_labelled_by_route_template_method_and_status(client):
    client.get("/v1/models/default")
    client.get("/v1/sensors/ghost")
    client.get("/no/such/path/123")
    text = client.get("/metrics").text
    assert 'tactile_requests_total{endpoint="/v1/models/{name}",method="GET",status="200"} 1.0' in text
    assert 'tactile_requests_total{endpoint="/v1/sensors/{sensor_id}",method="GET",status="404"} 1.0' in text
    assert 'tactile_requests_total{endpoint="unmatched",method="GET",status="404"} 1.0' in text
    assert "/no/such/path" not in text


# ------------------------------------------------------------------------------------------------ clear errors


def test_multipart_sensor_registration_names_the_expected_fields_and_takes_sample_frames(client):
    one = [("sample_frames", ("0.png", FR[0], "image/png"))]
    r = client.post("/v1/sensors", data={"id": "mp_tip", "model": "default", "note": "typo"}, files=one, headers=AUTH)
    assert r.status_code == 422 and "'note'" in r.json()["error"] and "'notes'" in r.json()["error"], r.text
    files = [("sample_frames", (f"{i}.png", f, "image/png")) for i, f in enumerate(frames(4, seed=5))]
    r = client.post("/v1/sensors", data={"id": "mp_tip", "model": "default"}, files=files, headers=AUTH)
    assert r.status_code == 201, r.text
    assert r.json()["shift"] is not None and r.json()["shift"]["frames"] == 4


def test_a_misnamed_upload_or_calibration_field_lists_the_fields(client):
    r = client.post(
        "/v1/models/default/versions",
        files={"weights": ("m.safetensors", b"x"), "manifest": ("m.json", b"{}")},
        headers=AUTH,
    )
    assert r.status_code == 422 and "'weights'" in r.json()["error"] and "'file'" in r.json()["error"], r.text
    r = client.post(
        "/v1/sensors/sim_tip_0/calibrations", files={"labels": ("t.csv", b"sensor_image,pose_z\n")}, headers=AUTH
    )
    assert r.status_code == 422 and "'labels'" in r.json()["error"] and "'targets'" in r.json()["error"], r.text


def test_replace_keeps_notes_overrides_and_reference_and_says_so(client):
    ref = base64.b64encode(FR[0]).decode()
    body = {
        "id": "rp_tip",
        "model": "default",
        "notes": "left index",
        "preprocess_overrides": {"input_mode": "raw"},
        "reference_frame": ref,
    }
    assert client.post("/v1/sensors", json=body, headers=AUTH).status_code == 201
    r = client.post("/v1/sensors", json={"id": "rp_tip", "model": "default:1", "replace": True}, headers=AUTH)
    assert r.status_code == 201, r.text
    out = r.json()
    assert out["replaced"] is True and set(out["kept"]) == {
        "notes",
        "preprocess_overrides",
        "reference_frame",
        "previous_model",
    }
    assert (
        out["notes"] == "left index"
        and out["preprocess_overrides"] == {"input_mode": "raw"}
        and out["has_reference_frame"]
    )
    # Given fields replace; the old binding can be rolled back to.
    r = client.post(
        "/v1/sensors", json={"id": "rp_tip", "model": "default", "notes": "", "replace": True}, headers=AUTH
    )
    assert r.json()["notes"] == "" and "notes" not in r.json()["kept"]
    assert client.post("/v1/sensors/rp_tip/rollback", headers=AUTH).json()["model"] == "default:1"
    from service.schemas import SensorCreate

    assert "are kept" in SensorCreate.model_json_schema()["properties"]["replace"]["description"]
